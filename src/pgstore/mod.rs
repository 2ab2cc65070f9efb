//! The gallery in PostgreSQL + pgvector: a second store behind the `gallery::store` traits, for
//! several stateless panoloc nodes sharing one database (and its streaming replicas).
//!
//! Panoramas, windows, images, settings and ingest jobs are tables (`migrations/postgres`, applied
//! at open); each window's descriptor is a `vector` row with an HNSW index chosen by its length
//! ([`ann`]). There is no head and nothing to seal: a window is indexed when its panorama commits.
//! Each node keeps the live panoramas' metadata in memory ([`PgView`]) and reloads it when the
//! database's write counter (`gallery_meta.generation`, bumped in every write transaction) moves:
//! after its own writes at once, and every [`REFRESH_EVERY`] for other nodes' writes.
//! Ingest jobs are taken with `FOR UPDATE SKIP LOCKED` under a lease ([`PgStore::claim_job`]), so
//! any number of nodes index at once and a dead node's job passes to another when its lease lapses.

mod ann;
mod copy;
mod import;
mod jobs;
mod view;

use std::collections::HashSet;
use std::str::FromStr;
use std::sync::{Arc, Weak};
use std::time::Duration;

use anyhow::{Context, bail, ensure};
use arc_swap::ArcSwap;
use sqlx::postgres::{PgConnectOptions, PgPool, PgPoolOptions, PgRow};
use sqlx::{Postgres, Row, Transaction};

pub use ann::AnnIndex;
pub use import::{ImportReport, PgImport};
pub use view::PgView;

use crate::gallery::{
    AddOutcome, CompactReport, DiskBytes, EnqueueError, GalleryConfig, GalleryStats, ImageSource, IndexedPanorama,
    IngestJob, LivePanoramas, LocalLayout, PanoramaRecord, Store, StoreView, Upload, WindowSpan, check_panorama,
};

static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("migrations/postgres");

/// How often a node looks for other nodes' writes.
pub const REFRESH_EVERY: Duration = Duration::from_secs(1);
const CONFIG: &str = "config";
const DIM: &str = "dim";
const CALIBRATION: &str = "calibration";
const WINDOW_ENCODING: &str = "window_encoding";
const LOCAL_LAYOUT: &str = "local_layout";
const GENERATION: &str = "generation";
/// The columns a [`PanoramaRecord`] is read from.
const PANORAMA_COLUMNS: &str = "p.id, p.external_id, p.lat, p.lon, p.heading_deg, p.captured_at, p.width, p.height, \
     p.image_sha256, i.extension, p.h_coverage_deg, p.v_coverage_deg, p.window_count, p.created_at, p.updated_at";

/// How a node talks to the database.
#[derive(Debug, Clone)]
pub struct PgOptions {
    pub max_connections: u32,
    /// The longest wait for a pooled connection (the database down, or the pool exhausted).
    pub acquire_timeout: Duration,
    /// The longest any one statement may run on the server.
    pub statement_timeout: Duration,
    /// Reads only (`serve --read-only`, e.g. over a streaming replica, where every write fails): the
    /// schema is checked rather than migrated, and each session is opened read-only, so a write
    /// this node should never make is refused by the database as well as by the service.
    pub read_only: bool,
}

impl Default for PgOptions {
    fn default() -> Self {
        Self {
            max_connections: 8,
            acquire_timeout: Duration::from_secs(5),
            statement_timeout: Duration::from_secs(30),
            read_only: false,
        }
    }
}

/// Whether a string names a Postgres database rather than a gallery directory.
pub fn is_database_url(s: &str) -> bool {
    s.starts_with("postgres://") || s.starts_with("postgresql://")
}

pub struct PgStore {
    pool: PgPool,
    current: Arc<ArcSwap<PgView>>,
    /// One reload of the view at a time.
    reload_lock: Arc<tokio::sync::Mutex<()>>,
    refresher: tokio::task::JoinHandle<()>,
    /// Image reads for clients (`open_image`) that may hold a pooled connection at once: a quarter
    /// of the pool, so a flood of them leaves the rest to searches, ingest and lease renewals.
    client_image_reads: tokio::sync::Semaphore,
}

/// How long a client's image read waits for its turn before it is refused ([`ImageReadsBusy`]).
const IMAGE_READ_WAIT: Duration = Duration::from_secs(1);

/// Every place for clients' image reads stayed taken for [`IMAGE_READ_WAIT`]; retry shortly.
#[derive(Debug, thiserror::Error)]
#[error("too many image reads at once")]
pub struct ImageReadsBusy;

impl Drop for PgStore {
    fn drop(&mut self) {
        self.refresher.abort();
    }
}

impl PgStore {
    /// Connects (pooled, with timeouts), applies the migrations, and checks the gallery's build
    /// settings against `create` (recorded when the database holds none yet). Call it on a
    /// multi-thread runtime: reads wait on it (see [`PgView`]).
    pub async fn open(url: &str, create: Option<&GalleryConfig>, options: &PgOptions) -> anyhow::Result<Self> {
        ensure!(!(options.read_only && create.is_some()), "a read-only Postgres store cannot create a gallery");
        let pool = connect(url, options).await?;
        let config = match meta(&pool, CONFIG).await? {
            Some(json) => serde_json::from_str::<GalleryConfig>(&json).context("the stored gallery config")?,
            None => {
                let Some(config) = create else {
                    bail!("{} holds no gallery yet; build one with `panoloc index --database-url`", redacted(url))
                };
                config.windows.validate()?;
                set_meta_once(&pool, CONFIG, &serde_json::to_string(config)?).await?;
                config.clone()
            }
        };
        if let Some(asked) = create {
            ensure!(
                asked == &config,
                "the gallery in {} was built with encoder {} and windows {}; asked for encoder {} and windows {}",
                redacted(url),
                config.encoder,
                serde_json::to_string(&config.windows)?,
                asked.encoder,
                serde_json::to_string(&asked.windows)?
            );
        }
        let view = load_view(&pool, Arc::new(config)).await?;
        let current = Arc::new(ArcSwap::from_pointee(view));
        let reload_lock = Arc::new(tokio::sync::Mutex::new(()));
        let refresher = tokio::spawn(refresh_loop(pool.clone(), Arc::downgrade(&current), Arc::clone(&reload_lock)));
        let client_image_reads = tokio::sync::Semaphore::new((options.max_connections as usize / 4).max(1));
        Ok(Self { pool, current, reload_lock, refresher, client_image_reads })
    }

    /// Reloads the view if the database has moved past it (other nodes' writes).
    pub async fn refresh(&self) -> anyhow::Result<()> {
        refresh(&self.pool, &self.current, &self.reload_lock).await
    }

    /// A stored image's bytes, by sha256 (every node reads the same table).
    pub async fn image(&self, sha256: &str) -> anyhow::Result<Option<Vec<u8>>> {
        Ok(sqlx::query_scalar("SELECT bytes FROM images WHERE sha256 = $1")
            .bind(sha256)
            .fetch_optional(&self.pool)
            .await?)
    }

    /// The ids of the live panoramas within `radius_m` (haversine) of `center`, asked of the
    /// database: the GPS prior as a WHERE clause on the indexed coordinates (`panoramas_position`).
    /// Search asks the view's grid instead (`StoreView::panoramas_near`: no round trip, the view
    /// holds every live panorama anyway); `bench prior` times the two and checks they agree.
    pub async fn ids_near(&self, center: (f64, f64), radius_m: f64) -> anyhow::Result<Vec<i64>> {
        let mut ids = Vec::new();
        for b in crate::gallery::bounding_boxes(center, radius_m) {
            let rows: Vec<(i64, f64, f64)> = sqlx::query_as(
                "SELECT id, lat, lon FROM panoramas WHERE state = 'ready' AND lat BETWEEN $1 AND $2 \
                 AND lon BETWEEN $3 AND $4",
            )
            .bind(b.min_lat)
            .bind(b.max_lat)
            .bind(b.min_lon)
            .bind(b.max_lon)
            .fetch_all(&self.pool)
            .await
            .context("the panoramas near a position")?;
            let within = |&(_, lat, lon): &(i64, f64, f64)| crate::geo::haversine_m((lat, lon), center) <= radius_m;
            ids.extend(rows.into_iter().filter(within).map(|(id, ..)| id));
        }
        ids.sort_unstable();
        ids.dedup();
        Ok(ids)
    }

    /// The index kind serving candidates, once the first descriptor fixed the dimension.
    pub fn ann_index(&self) -> Option<AnnIndex> {
        self.current.load().dim.map(AnnIndex::for_dim)
    }

    /// Makes the view reflect a write committed at `generation`: applies `change` to this node's
    /// view when nothing else was written since, reloads it otherwise.
    async fn publish(&self, generation: i64, change: impl FnOnce(&mut PgView)) -> anyhow::Result<()> {
        let _guard = self.reload_lock.lock().await;
        let current = self.current.load_full();
        if current.generation >= generation {
            return Ok(());
        }
        if current.generation + 1 == generation {
            let mut next = (*current).clone();
            change(&mut next);
            next.generation = generation;
            self.current.store(Arc::new(next));
            return Ok(());
        }
        let view = load_view(&self.pool, Arc::clone(&current.config)).await?;
        self.current.store(Arc::new(view));
        Ok(())
    }

    async fn add_batch(&self, batch: Vec<IndexedPanorama<'_>>) -> anyhow::Result<Vec<anyhow::Result<AddOutcome>>> {
        let view = self.snapshot();
        let config = view.config().clone();
        let mut dim = view.dim;
        let mut checked = Vec::with_capacity(batch.len());
        for panorama in &batch {
            let check =
                check_panorama(panorama, &config, dim).and_then(|()| check_local(panorama, view.local.as_ref()));
            if check.is_ok() {
                dim = dim.or_else(|| panorama.descriptors.first().map(Vec::len));
            }
            checked.push(check);
        }
        let mut tx = self.pool.begin().await?;
        if let Some(dim) = dim
            && view.dim.is_none()
        {
            fix_dimension(&mut tx, dim).await?;
        }
        let mut outcomes = Vec::with_capacity(batch.len());
        let mut added: Vec<PanoramaRecord> = Vec::new();
        let mut rows = copy::WindowRows::default();
        let mut seen: HashSet<&str> = HashSet::new();
        for (panorama, check) in batch.iter().zip(checked) {
            if let Err(err) = check {
                outcomes.push(Err(err));
                continue;
            }
            if !seen.insert(panorama.image_sha256.as_str()) {
                let first = added.iter().find(|p| p.image_sha256 == panorama.image_sha256).map(|p| p.id);
                outcomes.push(first.map(AddOutcome::Duplicate).context("a duplicate of a failed panorama"));
                continue;
            }
            match insert_panorama(&mut tx, panorama).await? {
                Inserted::Duplicate(id) => outcomes.push(Ok(AddOutcome::Duplicate(id))),
                Inserted::Refused(err) => outcomes.push(Err(err)),
                Inserted::Added(record) => {
                    for (window, descriptor) in panorama.windows.iter().zip(panorama.descriptors) {
                        rows.push(record.id, window, descriptor)?;
                    }
                    if let Some(blob) = panorama.local_features {
                        store_local_features(&mut tx, record.id, blob).await?;
                    }
                    outcomes.push(Ok(AddOutcome::Added(record.id)));
                    added.push(*record);
                }
            }
        }
        if added.is_empty() {
            tx.commit().await?;
            return Ok(outcomes);
        }
        crate::phase::mark("pg.windows_copy");
        let mut copy = tx.copy_in_raw(copy::COPY_WINDOWS).await?;
        copy.send(rows.finish()).await?;
        copy.finish().await.context("copying the windows in")?;
        let generation = bump_generation(&mut tx).await?;
        crate::phase::mark("pg.commit");
        tx.commit().await?;
        let dim = dim.expect("a panorama was added");
        self.publish(generation, move |view| {
            view.dim = Some(dim);
            for record in added {
                view.panoramas.insert(Arc::new(record));
            }
        })
        .await?;
        Ok(outcomes)
    }
}

/// A pool of connections to `url` (with the timeouts of `options`), its migrations applied.
async fn connect(url: &str, options: &PgOptions) -> anyhow::Result<PgPool> {
    let mut connect = PgConnectOptions::from_str(url)
        .context("a Postgres URL")?
        .application_name("panoloc")
        .options([("statement_timeout", format!("{}ms", options.statement_timeout.as_millis()))]);
    if options.read_only {
        connect = connect.options([("default_transaction_read_only", "on")]);
    }
    let pool = PgPoolOptions::new()
        .max_connections(options.max_connections)
        .acquire_timeout(options.acquire_timeout)
        .connect_with(connect)
        .await
        .with_context(|| format!("connecting to {}", redacted(url)))?;
    if options.read_only {
        // A replica refuses the migrations' writes: check them instead.
        check_migrated(&pool).await.with_context(|| format!("the Postgres gallery at {}", redacted(url)))?;
    } else {
        MIGRATOR.run(&pool).await.context("the Postgres gallery's migrations")?;
    }
    Ok(pool)
}

/// A URL without its password, for messages: `postgres://user:***@host/db`.
pub fn redacted(url: &str) -> String {
    let Some((scheme, rest)) = url.split_once("://") else { return url.to_owned() };
    match rest.split_once('@') {
        Some((user_info, host)) if user_info.contains(':') => {
            let user = user_info.split(':').next().unwrap_or_default();
            format!("{scheme}://{user}:***@{host}")
        }
        _ => url.to_owned(),
    }
}

/// A read-only node cannot migrate (a replica refuses writes), so it asks that a writer did: every
/// migration this build knows is applied.
async fn check_migrated(pool: &PgPool) -> anyhow::Result<()> {
    let applied: Vec<i64> =
        match sqlx::query_scalar("SELECT version FROM _sqlx_migrations WHERE success").fetch_all(pool).await {
            Ok(versions) => versions,
            Err(sqlx::Error::Database(db)) if db.code().as_deref() == Some("42P01") => Vec::new(),
            Err(err) => return Err(err.into()),
        };
    let missing: Vec<i64> = MIGRATOR.iter().map(|m| m.version).filter(|v| !applied.contains(v)).collect();
    ensure!(
        missing.is_empty(),
        "its schema lacks migrations {missing:?}; a read-only node does not migrate: start a writer node (or \
         `panoloc index --database-url`) on the primary first"
    );
    Ok(())
}

async fn meta(pool: &PgPool, key: &str) -> anyhow::Result<Option<String>> {
    Ok(sqlx::query_scalar("SELECT value FROM gallery_meta WHERE key = $1").bind(key).fetch_optional(pool).await?)
}

/// Records a setting that may be set once; a different value already there is an error.
async fn set_meta_once(pool: &PgPool, key: &str, value: &str) -> anyhow::Result<()> {
    sqlx::query("INSERT INTO gallery_meta (key, value) VALUES ($1, $2) ON CONFLICT (key) DO NOTHING")
        .bind(key)
        .bind(value)
        .execute(pool)
        .await?;
    let stored = meta(pool, key).await?.unwrap_or_default();
    ensure!(stored == value, "gallery {key} is {stored:?}, not {value:?}");
    Ok(())
}

/// Records the descriptor length (once for good) and makes the ANN index it allows.
async fn fix_dimension(tx: &mut Transaction<'_, Postgres>, dim: usize) -> anyhow::Result<()> {
    sqlx::query("INSERT INTO gallery_meta (key, value) VALUES ($1, $2) ON CONFLICT (key) DO NOTHING")
        .bind(DIM)
        .bind(dim.to_string())
        .execute(&mut **tx)
        .await?;
    let stored: String =
        sqlx::query_scalar("SELECT value FROM gallery_meta WHERE key = $1").bind(DIM).fetch_one(&mut **tx).await?;
    ensure!(stored == dim.to_string(), "descriptor of {dim} values; the gallery's are {stored}");
    sqlx::query(&AnnIndex::for_dim(dim).create_sql(dim)).execute(&mut **tx).await?;
    Ok(())
}

/// Bumps the write counter inside a write transaction; the row lock also orders the writes.
async fn bump_generation(tx: &mut Transaction<'_, Postgres>) -> anyhow::Result<i64> {
    let value: String =
        sqlx::query_scalar("UPDATE gallery_meta SET value = (value::bigint + 1)::text WHERE key = $1 RETURNING value")
            .bind(GENERATION)
            .fetch_one(&mut **tx)
            .await?;
    Ok(value.parse()?)
}

enum Inserted {
    Added(Box<PanoramaRecord>),
    Duplicate(i64),
    /// Not stored, for a reason of its own; the rest of the batch goes on.
    Refused(anyhow::Error),
}

/// The live panorama `p` would duplicate: one with the same image, or already under its reserved id.
async fn live_duplicate(tx: &mut Transaction<'_, Postgres>, p: &IndexedPanorama<'_>) -> anyhow::Result<Option<i64>> {
    Ok(sqlx::query_scalar(
        "SELECT id FROM panoramas WHERE state = 'ready' AND (image_sha256 = $1 OR id = $2) ORDER BY id LIMIT 1",
    )
    .bind(&p.image_sha256)
    .bind(p.reserved_id)
    .fetch_optional(&mut **tx)
    .await?)
}

/// The panorama's image and row (not its windows), under its reserved id or a fresh one. A live
/// panorama with the same image, or already under the reserved id (a job indexed twice), is a duplicate.
async fn insert_panorama(tx: &mut Transaction<'_, Postgres>, p: &IndexedPanorama<'_>) -> anyhow::Result<Inserted> {
    if let Some(id) = p.reserved_id {
        // FOR SHARE: a cancel waits for this commit (and then finds the panorama to tombstone), or
        // this add sees the cancel it waited for.
        let states: Vec<String> = sqlx::query_scalar("SELECT state FROM ingest_jobs WHERE panorama_id = $1 FOR SHARE")
            .bind(id)
            .fetch_all(&mut **tx)
            .await?;
        if states.iter().any(|s| s == "cancelled") {
            return Ok(Inserted::Refused(crate::gallery::JobCancelled(id).into()));
        }
    }
    let existing = live_duplicate(tx, p).await?;
    if let Some(id) = existing {
        return Ok(Inserted::Duplicate(id));
    }
    if let Some(external_id) = &p.meta.external_id {
        let holder: Option<i64> =
            sqlx::query_scalar("SELECT id FROM panoramas WHERE state = 'ready' AND external_id = $1")
                .bind(external_id)
                .fetch_optional(&mut **tx)
                .await?;
        if let Some(holder) = holder {
            return Ok(Inserted::Refused(anyhow::anyhow!(
                "external id {external_id:?} already belongs to panorama {holder}"
            )));
        }
    }
    store_image(tx, &p.image_sha256, p.image_extension, p.image_bytes).await?;
    let (lat, lon) = p.meta.position.unzip();
    let row = sqlx::query(&format!(
        "WITH p AS (INSERT INTO panoramas (id, external_id, lat, lon, heading_deg, captured_at, width, height, \
         image_sha256, h_coverage_deg, v_coverage_deg, window_count, state) \
         VALUES (COALESCE($1, nextval('panorama_ids')), $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, 'ready') \
         ON CONFLICT DO NOTHING RETURNING *) SELECT {PANORAMA_COLUMNS} FROM p JOIN images i ON i.sha256 = p.image_sha256"
    ))
    .bind(p.reserved_id)
    .bind(&p.meta.external_id)
    .bind(lat)
    .bind(lon)
    .bind(p.meta.heading_deg)
    .bind(&p.meta.captured_at)
    .bind(i32::try_from(p.width)?)
    .bind(i32::try_from(p.height)?)
    .bind(&p.image_sha256)
    .bind(p.meta.coverage.map(|c| c.horizontal_deg))
    .bind(p.meta.coverage.map(|c| c.vertical_deg))
    .bind(i32::try_from(p.windows.len())?)
    .fetch_optional(&mut **tx)
    .await?;
    match row {
        Some(row) => Ok(Inserted::Added(Box::new(record_from_row(&row)?))),
        None => lost_race(tx, p).await,
    }
}

/// The insert met a row that another transaction committed after this one looked (two nodes
/// indexing one job at once, when a lease lapsed under a live node): the panorama is there, once;
/// this add is its duplicate. Read again, now that the other transaction is visible.
async fn lost_race(tx: &mut Transaction<'_, Postgres>, p: &IndexedPanorama<'_>) -> anyhow::Result<Inserted> {
    let existing = live_duplicate(tx, p).await?;
    Ok(match existing {
        Some(id) => Inserted::Duplicate(id),
        None => Inserted::Refused(match &p.meta.external_id {
            Some(external_id) => anyhow::anyhow!("external id {external_id:?} was just taken by another panorama"),
            None => anyhow::anyhow!("panorama id {:?} is taken by a deleted panorama", p.reserved_id),
        }),
    })
}

/// Refuses local features a gallery without a layout, or of another layout, would keep.
fn check_local(panorama: &IndexedPanorama<'_>, layout: Option<&LocalLayout>) -> anyhow::Result<()> {
    let Some(blob) = panorama.local_features else { return Ok(()) };
    let layout = layout.context("the gallery keeps no local features (no layout was set)")?;
    layout.check_blob(blob, panorama.windows.len())
}

/// A panorama's local features, in its add's transaction (a second write replaces the first).
async fn store_local_features(tx: &mut Transaction<'_, Postgres>, panorama_id: i64, blob: &[u8]) -> anyhow::Result<()> {
    sqlx::query(
        "INSERT INTO local_features (panorama_id, blob) VALUES ($1, $2)          ON CONFLICT (panorama_id) DO UPDATE SET blob = EXCLUDED.blob",
    )
    .bind(panorama_id)
    .bind(blob)
    .execute(&mut **tx)
    .await
    .context("storing the local features")?;
    Ok(())
}

/// Stores an image once per sha256.
async fn store_image(
    tx: &mut Transaction<'_, Postgres>,
    sha256: &str,
    extension: &str,
    bytes: &[u8],
) -> anyhow::Result<()> {
    sqlx::query("INSERT INTO images (sha256, extension, bytes) VALUES ($1, $2, $3) ON CONFLICT (sha256) DO NOTHING")
        .bind(sha256)
        .bind(extension)
        .bind(bytes)
        .execute(&mut **tx)
        .await?;
    Ok(())
}

/// Where a stored image is named, as the embedded store names its files (`images/ab/<sha256>.<ext>`);
/// here it is a key into the `images` table.
fn image_path(sha256: &str, extension: &str) -> String {
    format!("images/{}/{sha256}.{extension}", sha256.get(..2).unwrap_or("00"))
}

fn record_from_row(row: &PgRow) -> anyhow::Result<PanoramaRecord> {
    let id: i64 = row.try_get("id")?;
    let sha256: String = row.try_get("image_sha256")?;
    let extension: String = row.try_get("extension")?;
    let coverage = match (row.try_get::<Option<f64>, _>("h_coverage_deg")?, row.try_get("v_coverage_deg")?) {
        (Some(h), Some(v)) => Some(crate::windows::Coverage::new(h, v)?),
        (None, None) => None,
        _ => bail!("panorama {id} has half a coverage"),
    };
    let lat: Option<f64> = row.try_get("lat")?;
    let lon: Option<f64> = row.try_get("lon")?;
    Ok(PanoramaRecord {
        id,
        external_id: row.try_get("external_id")?,
        position: lat.zip(lon),
        heading_deg: row.try_get("heading_deg")?,
        captured_at: row.try_get("captured_at")?,
        width: u32::try_from(row.try_get::<i32, _>("width")?)?,
        height: u32::try_from(row.try_get::<i32, _>("height")?)?,
        image_path: image_path(&sha256, &extension),
        image_sha256: sha256,
        coverage,
        created_at: row.try_get("created_at")?,
        updated_at: row.try_get("updated_at")?,
        windows: WindowSpan::Table { count: u32::try_from(row.try_get::<i32, _>("window_count")?)? },
    })
}

/// The whole view from the database, as of its current write counter.
async fn load_view(pool: &PgPool, config: Arc<GalleryConfig>) -> anyhow::Result<PgView> {
    let mut tx = pool.begin().await?;
    // One snapshot of the database for the counter and the rows.
    sqlx::query("SET TRANSACTION ISOLATION LEVEL REPEATABLE READ READ ONLY").execute(&mut *tx).await?;
    let generation: String = sqlx::query_scalar("SELECT value FROM gallery_meta WHERE key = $1")
        .bind(GENERATION)
        .fetch_one(&mut *tx)
        .await?;
    let dim: Option<String> =
        sqlx::query_scalar("SELECT value FROM gallery_meta WHERE key = $1").bind(DIM).fetch_optional(&mut *tx).await?;
    let local: Option<String> = sqlx::query_scalar("SELECT value FROM gallery_meta WHERE key = $1")
        .bind(LOCAL_LAYOUT)
        .fetch_optional(&mut *tx)
        .await?;
    let rows = sqlx::query(&format!(
        "SELECT {PANORAMA_COLUMNS} FROM panoramas p JOIN images i ON i.sha256 = p.image_sha256 \
         WHERE p.state = 'ready' ORDER BY p.id"
    ))
    .fetch_all(&mut *tx)
    .await?;
    tx.commit().await?;
    let mut panoramas = LivePanoramas::default();
    for row in &rows {
        panoramas.insert(Arc::new(record_from_row(row)?));
    }
    Ok(PgView {
        config,
        panoramas,
        dim: dim.map(|d| d.parse()).transpose()?,
        local: local.map(|json| serde_json::from_str(&json).context("the stored local-features layout")).transpose()?,
        generation: generation.parse()?,
        pool: pool.clone(),
        runtime: tokio::runtime::Handle::current(),
    })
}

async fn refresh(pool: &PgPool, current: &ArcSwap<PgView>, lock: &tokio::sync::Mutex<()>) -> anyhow::Result<()> {
    let generation: String =
        sqlx::query_scalar("SELECT value FROM gallery_meta WHERE key = $1").bind(GENERATION).fetch_one(pool).await?;
    let _guard = lock.lock().await;
    let view = current.load_full();
    if generation.parse::<i64>()? > view.generation {
        current.store(Arc::new(load_view(pool, Arc::clone(&view.config)).await?));
    }
    Ok(())
}

/// Follows other nodes' writes until the store is dropped. A database that is down is retried on
/// the next tick; the view meanwhile stays what it was.
async fn refresh_loop(pool: PgPool, current: Weak<ArcSwap<PgView>>, lock: Arc<tokio::sync::Mutex<()>>) {
    let mut tick = tokio::time::interval(REFRESH_EVERY);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tick.tick().await;
        let Some(current) = current.upgrade() else { return };
        if let Err(err) = refresh(&pool, &current, &lock).await {
            tracing::debug!("the Postgres gallery's view was not refreshed: {err:#}");
        }
    }
}

impl Store for PgStore {
    type View = PgView;

    fn snapshot(&self) -> Arc<PgView> {
        self.current.load_full()
    }

    fn config(&self) -> GalleryConfig {
        self.current.load().config.as_ref().clone()
    }

    async fn add(&self, panorama: IndexedPanorama<'_>) -> anyhow::Result<AddOutcome> {
        self.add_batch(vec![panorama]).await?.pop().expect("one outcome per panorama")
    }

    async fn add_many(&self, batch: Vec<IndexedPanorama<'_>>) -> anyhow::Result<Vec<anyhow::Result<AddOutcome>>> {
        self.add_batch(batch).await
    }

    async fn delete(&self, id: i64) -> anyhow::Result<bool> {
        let mut tx = self.pool.begin().await?;
        let deleted = sqlx::query(
            "UPDATE panoramas SET state = 'deleted', updated_at = to_char(now() AT TIME ZONE 'UTC', \
             'YYYY-MM-DD\"T\"HH24:MI:SS.MS\"Z\"') WHERE id = $1 AND state = 'ready'",
        )
        .bind(id)
        .execute(&mut *tx)
        .await?
        .rows_affected()
            == 1;
        if !deleted {
            return Ok(false);
        }
        sqlx::query("DELETE FROM windows WHERE panorama_id = $1").bind(id).execute(&mut *tx).await?;
        sqlx::query("DELETE FROM local_features WHERE panorama_id = $1").bind(id).execute(&mut *tx).await?;
        let generation = bump_generation(&mut tx).await?;
        tx.commit().await?;
        self.publish(generation, |view| {
            view.panoramas.remove(id);
        })
        .await?;
        Ok(true)
    }

    async fn enqueue(&self, upload: Upload<'_>) -> Result<(IngestJob, bool), EnqueueError> {
        jobs::enqueue(&self.pool, upload).await
    }

    async fn job(&self, id: i64) -> anyhow::Result<Option<IngestJob>> {
        jobs::job(&self.pool, "j.id = $1", id).await
    }

    async fn job_for_panorama(&self, panorama_id: i64) -> anyhow::Result<Option<IngestJob>> {
        jobs::job(&self.pool, "j.panorama_id = $1", panorama_id).await
    }

    async fn queued_jobs(&self) -> anyhow::Result<Vec<IngestJob>> {
        jobs::queued(&self.pool).await
    }

    async fn claim_job(&self, lease: Duration) -> anyhow::Result<Option<IngestJob>> {
        jobs::claim(&self.pool, lease).await
    }

    async fn renew_job(&self, id: i64, lease: Duration) -> anyhow::Result<bool> {
        jobs::renew(&self.pool, id, lease).await
    }

    async fn finish_job(&self, id: i64, outcome: Result<(), String>) -> anyhow::Result<bool> {
        jobs::finish(&self.pool, id, outcome).await
    }

    async fn cancel_queued(&self, panorama_id: i64) -> anyhow::Result<bool> {
        jobs::cancel_queued(&self.pool, panorama_id).await
    }

    async fn queued_job_count(&self) -> anyhow::Result<i64> {
        Ok(sqlx::query_scalar("SELECT count(*) FROM ingest_jobs WHERE state = 'queued'").fetch_one(&self.pool).await?)
    }

    /// Nothing to seal: every window is in the index once its panorama commits.
    async fn seal(&self) -> anyhow::Result<Option<i64>> {
        Ok(None)
    }

    /// Purges tombstoned panoramas and the images nothing needs any more, then vacuums the
    /// windows (which also removes deleted rows from the HNSW graph).
    async fn compact(&self) -> anyhow::Result<CompactReport> {
        let mut tx = self.pool.begin().await?;
        let purged =
            sqlx::query("DELETE FROM panoramas WHERE state = 'deleted'").execute(&mut *tx).await?.rows_affected();
        sqlx::query(
            "DELETE FROM images i WHERE NOT EXISTS (SELECT 1 FROM panoramas p WHERE p.image_sha256 = i.sha256) \
             AND NOT EXISTS (SELECT 1 FROM ingest_jobs j WHERE j.image_sha256 = i.sha256 AND j.state = 'queued')",
        )
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        sqlx::query("VACUUM (ANALYZE) windows").execute(&self.pool).await?;
        Ok(CompactReport {
            segments_before: 0,
            segments_after: 0,
            dead_rows: 0,
            purged_panoramas: usize::try_from(purged)?,
        })
    }

    async fn verify(&self) -> anyhow::Result<Vec<String>> {
        let view = self.snapshot();
        let mut problems = Vec::new();
        let rows: Vec<(i64, i32, i64, Option<bool>)> = sqlx::query_as(
            "SELECT p.id, p.window_count, (SELECT count(*) FROM windows w WHERE w.panorama_id = p.id), \
             encode(sha256(i.bytes), 'hex') = p.image_sha256 FROM panoramas p \
             LEFT JOIN images i ON i.sha256 = p.image_sha256 WHERE p.state = 'ready' ORDER BY p.id",
        )
        .fetch_all(&self.pool)
        .await?;
        for (id, count, stored, image_ok) in rows {
            if let Some(p) = view.panorama(id) {
                let planned = view.windows_of(p).map(|w| w.len()).unwrap_or(0);
                if planned != count as usize {
                    problems.push(format!("panorama {id}: {count} windows, the plan has {planned}"));
                }
            }
            if stored != i64::from(count) {
                problems.push(format!("panorama {id}: {stored} window rows for {count} windows"));
            }
            match image_ok {
                Some(true) => {}
                Some(false) => problems.push(format!("panorama {id}: its image does not match its sha256")),
                None => problems.push(format!("panorama {id}: its image is missing")),
            }
        }
        let orphans: i64 = sqlx::query_scalar(
            "SELECT count(*) FROM windows w JOIN panoramas p ON p.id = w.panorama_id WHERE p.state <> 'ready'",
        )
        .fetch_one(&self.pool)
        .await?;
        if orphans > 0 {
            problems.push(format!("{orphans} window rows belong to deleted panoramas"));
        }
        if let Some(dim) = view.dim {
            let wrong: i64 = sqlx::query_scalar("SELECT count(*) FROM windows WHERE vector_dims(embedding) <> $1")
                .bind(dim as i32)
                .fetch_one(&self.pool)
                .await?;
            if wrong > 0 {
                problems.push(format!("{wrong} window descriptors are not {dim}-d"));
            }
        }
        Ok(problems)
    }

    async fn stats(&self) -> anyhow::Result<GalleryStats> {
        let view = self.snapshot();
        let row = sqlx::query(
            "SELECT (SELECT count(*) FROM panoramas WHERE state = 'deleted') AS tombstones, \
             (SELECT count(*) FROM windows) AS rows, \
             pg_total_relation_size('panoramas') + pg_total_relation_size('gallery_meta') \
               + pg_total_relation_size('ingest_jobs') AS catalog, \
             pg_table_size('windows') AS segments, pg_indexes_size('windows') AS ann, \
             pg_total_relation_size('images') AS images",
        )
        .fetch_one(&self.pool)
        .await?;
        let rows = usize::try_from(row.try_get::<i64, _>("rows")?)?;
        let bytes = DiskBytes {
            catalog: u64::try_from(row.try_get::<i64, _>("catalog")?)?,
            segments: u64::try_from(row.try_get::<i64, _>("segments")?)?,
            ann: u64::try_from(row.try_get::<i64, _>("ann")?)?,
            images: u64::try_from(row.try_get::<i64, _>("images")?)?,
            // The tables stay in $PANOLOC_HOME/tables: a Postgres gallery carries none.
            tables: 0,
        };
        let config = view.config();
        Ok(GalleryStats {
            encoder: config.encoder.0.clone(),
            windows_config: config.windows.clone(),
            dtype: config.dtype,
            panoramas: view.panorama_count(),
            tombstones: usize::try_from(row.try_get::<i64, _>("tombstones")?)?,
            windows: view.live_window_count(),
            head_windows: 0,
            sealed_rows: rows,
            dead_rows: 0,
            segments: 0,
            bytes_per_window: (bytes.segments + bytes.ann) as f64 / rows.max(1) as f64,
            bytes,
        })
    }

    async fn stored_calibration(&self) -> anyhow::Result<Option<String>> {
        meta(&self.pool, CALIBRATION).await
    }

    async fn set_stored_calibration(&self, json: &str) -> anyhow::Result<()> {
        sqlx::query(
            "INSERT INTO gallery_meta (key, value) VALUES ($1, $2) ON CONFLICT (key) DO UPDATE SET value = EXCLUDED.value",
        )
        .bind(CALIBRATION)
        .bind(json)
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    async fn window_encoding(&self) -> anyhow::Result<Option<String>> {
        meta(&self.pool, WINDOW_ENCODING).await
    }

    async fn set_window_encoding(&self, encoding: &str) -> anyhow::Result<()> {
        set_meta_once(&self.pool, WINDOW_ENCODING, encoding).await.context("window encoding")
    }

    async fn set_local_layout(&self, layout: &LocalLayout) -> anyhow::Result<()> {
        let json = serde_json::to_string(layout)?;
        let mut tx = self.pool.begin().await?;
        let inserted =
            sqlx::query("INSERT INTO gallery_meta (key, value) VALUES ($1, $2) ON CONFLICT (key) DO NOTHING")
                .bind(LOCAL_LAYOUT)
                .bind(&json)
                .execute(&mut *tx)
                .await?
                .rows_affected()
                == 1;
        if !inserted {
            let stored: String = sqlx::query_scalar("SELECT value FROM gallery_meta WHERE key = $1")
                .bind(LOCAL_LAYOUT)
                .fetch_one(&mut *tx)
                .await?;
            let stored: LocalLayout = serde_json::from_str(&stored).context("the stored local-features layout")?;
            ensure!(&stored == layout, "the gallery's local features are {stored:?}, not {layout:?}");
            return Ok(());
        }
        let generation = bump_generation(&mut tx).await?;
        tx.commit().await?;
        let layout = layout.clone();
        self.publish(generation, move |view| view.local = Some(layout)).await
    }

    async fn put_local_features(&self, panorama: &PanoramaRecord, blob: &[u8]) -> anyhow::Result<()> {
        let layout =
            self.snapshot().local.clone().context("the gallery keeps no local features (no layout was set)")?;
        layout.check_blob(blob, panorama.windows.count() as usize)?;
        let mut tx = self.pool.begin().await?;
        store_local_features(&mut tx, panorama.id, blob).await?;
        tx.commit().await?;
        Ok(())
    }

    /// From the `images` table (the path is only its name there), so every node reads every upload.
    async fn read_image(&self, image_path: &str, image_sha256: &str) -> anyhow::Result<Vec<u8>> {
        self.image(image_sha256).await?.with_context(|| format!("the Postgres gallery holds no image {image_path}"))
    }

    /// The row's bytes, read while holding one of the places of `client_image_reads`.
    async fn open_image(&self, _image_path: &str, image_sha256: &str) -> anyhow::Result<Option<ImageSource>> {
        let _turn = tokio::time::timeout(IMAGE_READ_WAIT, self.client_image_reads.acquire())
            .await
            .map_err(|_| ImageReadsBusy)?
            .context("the image read semaphore is closed")?;
        Ok(self.image(image_sha256).await?.map(ImageSource::Bytes))
    }

    async fn ping(&self) -> anyhow::Result<()> {
        sqlx::query("SELECT 1").execute(&self.pool).await.context("the Postgres gallery")?;
        Ok(())
    }
}

/// Whether an error is the database being out of reach (down, refusing connections, the pool's
/// acquire timeout), not a fault of the request or the data: the service answers 503 and retries.
pub fn is_unavailable(err: &anyhow::Error) -> bool {
    err.chain().filter_map(|e| e.downcast_ref::<sqlx::Error>()).any(|e| match e {
        sqlx::Error::PoolTimedOut | sqlx::Error::PoolClosed | sqlx::Error::Io(_) | sqlx::Error::Tls(_) => true,
        sqlx::Error::WorkerCrashed => true,
        sqlx::Error::Database(db) => {
            let code = db.code().unwrap_or_default();
            // 08: connection exceptions; 57P01-57P03: the server shutting down, terminating backends or
            // not yet accepting connections; 53300: too many connections; 55000 with this message: a
            // database closed to connections (`ALLOW_CONNECTIONS false`).
            code.starts_with("08")
                || matches!(&*code, "57P01" | "57P02" | "57P03" | "53300")
                || (code == "55000" && db.message().contains("not currently accepting connections"))
        }
        _ => false,
    })
}
