//! The gallery catalog in SQLite (sqlx): panoramas, windows, segments and the build configuration.
//!
//! Every change that makes something searchable or unsearchable is one transaction here, so the
//! catalog alone decides what the gallery holds. Files it does not name are garbage from a crash.

use std::collections::HashMap;
use std::path::Path;
use std::str::FromStr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::{Context, bail};
use sqlx::pool::PoolConnection;
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteConnection, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};
use sqlx::{Row, Sqlite};

use crate::windows::Coverage;

mod jobs;

static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("migrations/sqlite");

/// What is known about a panorama besides its pixels: from a manifest, EXIF/XMP or a file name.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PanoramaMeta {
    pub external_id: Option<String>,
    /// WGS84 (lat, lon) in degrees.
    pub position: Option<(f64, f64)>,
    /// Compass bearing of the centre column (yaw 180°).
    pub heading_deg: Option<f64>,
    pub captured_at: Option<String>,
    /// What the image covers, when it is not a full 360° x 180° panorama.
    pub coverage: Option<Coverage>,
}

/// A panorama as it is about to be stored.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct NewPanorama {
    pub meta: PanoramaMeta,
    pub width: u32,
    pub height: u32,
    pub image_sha256: String,
    /// Relative to the gallery directory.
    pub image_path: String,
    /// The id an ingest job reserved for it; a fresh one when None.
    pub reserved_id: Option<i64>,
}

/// A panorama as the catalog stores it.
#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct PanoramaRow {
    pub id: i64,
    pub external_id: Option<String>,
    pub lat: Option<f64>,
    pub lon: Option<f64>,
    pub heading_deg: Option<f64>,
    pub captured_at: Option<String>,
    pub width: i64,
    pub height: i64,
    pub image_sha256: String,
    pub image_path: String,
    pub h_coverage_deg: Option<f64>,
    pub v_coverage_deg: Option<f64>,
    pub state: String,
    pub created_at: String,
    pub updated_at: String,
}

/// A window to store in the head: index, yaw, FoV and its descriptor.
pub type WindowInsert<'a> = (u32, f64, f64, &'a [f32]);

/// What storing one panorama of a batch did.
#[derive(Debug, Clone, PartialEq)]
pub enum Inserted {
    Added(Box<PanoramaRow>),
    /// The live panorama that already has this image; nothing was stored.
    Existing(i64),
}

/// One window of a live panorama: in a segment, or in the head with its descriptor inline.
#[derive(Debug, Clone, PartialEq)]
pub struct WindowRow {
    pub panorama_id: i64,
    pub window_index: u32,
    pub yaw_deg: f64,
    pub fov_deg: f64,
    pub location: WindowLocation,
}

#[derive(Debug, Clone, PartialEq)]
pub enum WindowLocation {
    Segment { segment_id: i64, row: u32 },
    Head { descriptor: Vec<f32> },
}

/// A sealed panorama's windows: consecutive rows of one segment from `first_row`, in window order.
#[derive(Debug, Clone, PartialEq)]
pub struct SealedRange {
    pub panorama_id: i64,
    pub segment_id: i64,
    pub first_row: u32,
    /// Per row, in row order.
    pub windows: Vec<SealedWindowAngles>,
}

/// A sealed segment's catalog entry; paths are relative to the gallery directory.
#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct SegmentRow {
    pub id: i64,
    pub file: String,
    pub ann_dir: Option<String>,
    pub row_count: i64,
    /// Checksum of the segment file (`xxh3:<hex>`; `blake3:<hex>` or a bare sha256 from before, see
    /// `gallery::checksum`); None in a gallery sealed before checksums were recorded.
    pub file_sha256: Option<String>,
    /// Checksum of the graph (see `ann::AnnIndex::checksum`).
    pub ann_sha256: Option<String>,
}

/// A window of a segment, as repair needs it: whose it is and whether that panorama is live.
#[derive(Debug, Clone, PartialEq)]
pub struct SegmentWindow {
    pub panorama_id: i64,
    pub window_index: u32,
    pub row: u32,
    pub live: bool,
}

/// Where one window goes when a segment is written.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RowAssignment {
    pub panorama_id: i64,
    pub window_index: u32,
    pub row: u32,
}

/// The rows a snapshot is built from, as one transaction saw them (see [`Catalog::read_state`]).
pub struct CatalogState {
    pub data_version: i64,
    pub segments: Vec<SegmentRow>,
    /// The `windows` rows of live panoramas (the head's), by panorama and window index.
    pub windows: Vec<WindowRow>,
    /// Each live sealed panorama's row range, by panorama.
    pub sealed: Vec<SealedRange>,
    /// The live panoramas, by id.
    pub panoramas: Vec<PanoramaRow>,
}

pub struct Catalog {
    pool: SqlitePool,
    /// Whether `segments` has the checksum columns (a read-only open of a catalog that no writer of
    /// this version has migrated yet lacks them).
    has_checksums: bool,
    /// Whether `sealed_panoramas` exists (migration 0006); without it, as in a read-only open of an
    /// older catalog, every sealed window is a `windows` row. Checked again while false: a writer
    /// may migrate the catalog under a reader that follows it.
    has_sealed_panoramas: AtomicBool,
}

impl Catalog {
    /// Closes every connection (checkpointing the WAL), waiting for them to finish.
    pub(super) async fn close(&self) {
        self.pool.close().await;
    }

    /// Starts a write transaction (see [`WriteTx`]).
    pub(super) async fn begin_write(&self) -> anyhow::Result<WriteTx> {
        WriteTx::begin(&self.pool).await
    }
}

/// One write transaction on the catalog's connection, with `BEGIN IMMEDIATE`, `COMMIT` and
/// `ROLLBACK` issued by hand, and ended by [`WriteTx::finish`]: a failed body or commit is rolled
/// back on the spot, so the connection goes back to the pool outside any transaction.
///
/// Why not sqlx's `Transaction`: when SQLite aborts a transaction by itself (a full disk, an I/O
/// error), sqlx's `ROLLBACK TO SAVEPOINT` fails and its nesting counter stays up, so every later
/// `begin` on the pooled connection became a savepoint inside a transaction that never commits:
/// writes were acknowledged, served from memory, and lost at the next restart. A `ROLLBACK` that
/// finds no transaction is what we want here; one that fails otherwise, or a `WriteTx` dropped
/// unfinished (a cancelled request), closes the connection instead, which rolls back too. Closing
/// is the last resort: reopening may need disk space (SQLite's WAL index) that a full disk lacks.
pub(super) struct WriteTx {
    conn: PoolConnection<Sqlite>,
    finished: bool,
}

impl WriteTx {
    async fn begin(pool: &SqlitePool) -> anyhow::Result<Self> {
        let conn = pool.acquire().await?;
        let mut tx = Self { conn, finished: false };
        sqlx::query("BEGIN IMMEDIATE").execute(tx.conn()).await?;
        Ok(tx)
    }

    pub(super) fn conn(&mut self) -> &mut SqliteConnection {
        &mut self.conn
    }

    /// Commits when the body succeeded, else rolls back; a failed commit is rolled back too.
    pub(super) async fn finish<T>(mut self, body: anyhow::Result<T>) -> anyhow::Result<T> {
        let outcome = match body {
            Ok(value) => match sqlx::query("COMMIT").execute(self.conn()).await {
                Ok(_) => {
                    self.finished = true;
                    return Ok(value);
                }
                Err(err) => Err(anyhow::Error::from(err).context("committing the catalog transaction")),
            },
            Err(err) => Err(err),
        };
        match sqlx::query("ROLLBACK").execute(self.conn()).await {
            Ok(_) => self.finished = true,
            // SQLite already rolled it back (as it does on a full disk).
            Err(err) if err.to_string().contains("no transaction is active") => self.finished = true,
            Err(err) => tracing::warn!(%err, "rolling back a catalog transaction failed; closing its connection"),
        }
        outcome
    }
}

/// Runs `step` inside a savepoint. An error that only concerns this step (a constraint violation)
/// rolls the savepoint back and is returned as `Ok(Err(..))`, keeping the rest of the transaction;
/// any other error is the transaction's and comes back as `Err`.
async fn savepoint<T>(
    conn: &mut SqliteConnection,
    step: impl AsyncFnOnce(&mut SqliteConnection) -> anyhow::Result<T>,
) -> anyhow::Result<anyhow::Result<T>> {
    sqlx::query("SAVEPOINT step").execute(&mut *conn).await?;
    match step(&mut *conn).await {
        Ok(value) => {
            sqlx::query("RELEASE step").execute(&mut *conn).await?;
            Ok(Ok(value))
        }
        Err(err) if is_constraint_violation(&err) => {
            sqlx::query("ROLLBACK TO step").execute(&mut *conn).await?;
            sqlx::query("RELEASE step").execute(&mut *conn).await?;
            Ok(Err(err))
        }
        Err(err) => Err(err),
    }
}

impl Drop for WriteTx {
    fn drop(&mut self) {
        if !self.finished {
            self.conn.close_on_drop();
        }
    }
}

/// A unique or other constraint violation: the row's fault, not the database's.
fn is_constraint_violation(err: &anyhow::Error) -> bool {
    err.chain().any(|cause| {
        cause.downcast_ref::<ConstraintViolation>().is_some()
            || cause
                .downcast_ref::<sqlx::Error>()
                .and_then(|e| e.as_database_error())
                .is_some_and(|d| d.is_unique_violation() || d.is_check_violation() || d.is_foreign_key_violation())
    })
}

/// A row refused by a constraint, with a message for people.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
struct ConstraintViolation(&'static str);

const PANORAMA_COLUMNS: &str = "id, external_id, lat, lon, heading_deg, captured_at, width, height, image_sha256, \
     image_path, h_coverage_deg, v_coverage_deg, state, created_at, updated_at";

impl Catalog {
    /// Opens (creating and migrating when `writable`) the catalog at `path`.
    pub async fn open(path: &Path, writable: bool) -> anyhow::Result<Self> {
        let options = SqliteConnectOptions::from_str("sqlite://")?
            .filename(path)
            .create_if_missing(writable)
            .read_only(!writable)
            .journal_mode(SqliteJournalMode::Wal)
            // FULL: a commit is on disk before it is acknowledged.
            .synchronous(SqliteSynchronous::Full)
            .foreign_keys(true)
            .busy_timeout(Duration::from_secs(10));
        let options = if writable && !path.exists() {
            // Takes effect only when the file is created (before the first table); kept so that every
            // catalog has the same layout. Sealing shrinks with a plain `VACUUM` (`shrink_after_seal`).
            // Not on an existing catalog: there the pragma is a write (SQLite rewrites the header's
            // vacuum flag in a transaction), and opening must need no free disk space.
            options.pragma("auto_vacuum", "incremental")
        } else {
            options
        };
        // One connection: the gallery has one writer, and SQLite serialises writes anyway.
        let pool = SqlitePoolOptions::new()
            .max_connections(1)
            // Kept for the process's life: `data_version` is per connection.
            .idle_timeout(None)
            .max_lifetime(None)
            .connect_with(options)
            .await
            .with_context(|| format!("opening gallery catalog {}", path.display()))?;
        if writable {
            MIGRATOR.run(&pool).await.context("migrating the gallery catalog")?;
        }
        let has_checksums: i64 =
            sqlx::query_scalar("SELECT count(*) FROM pragma_table_info('segments') WHERE name = 'file_sha256'")
                .fetch_one(&pool)
                .await?;
        Ok(Self { pool, has_checksums: has_checksums == 1, has_sealed_panoramas: AtomicBool::new(false) })
    }

    /// Whether the catalog has `sealed_panoramas`; once it has, it always will.
    async fn has_sealed_panoramas<'e>(&self, on: impl sqlx::SqliteExecutor<'e>) -> anyhow::Result<bool> {
        if self.has_sealed_panoramas.load(Ordering::Relaxed) {
            return Ok(true);
        }
        let found: i64 =
            sqlx::query_scalar("SELECT count(*) FROM sqlite_schema WHERE type = 'table' AND name = 'sealed_panoramas'")
                .fetch_one(on)
                .await?;
        self.has_sealed_panoramas.store(found == 1, Ordering::Relaxed);
        Ok(found == 1)
    }

    pub async fn meta(&self, key: &str) -> anyhow::Result<Option<String>> {
        let row =
            sqlx::query("SELECT value FROM gallery_meta WHERE key = ?").bind(key).fetch_optional(&self.pool).await?;
        Ok(row.map(|r| r.get(0)))
    }

    /// Sets `key`, replacing any value (for settings that may change, unlike the build settings).
    pub async fn set_meta(&self, key: &str, value: &str) -> anyhow::Result<()> {
        sqlx::query("INSERT INTO gallery_meta (key, value) VALUES (?, ?) ON CONFLICT (key) DO UPDATE SET value = excluded.value")
            .bind(key)
            .bind(value)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// Sets `key` once; a different existing value is an error (a gallery's build settings are fixed).
    pub async fn set_meta_once(&self, key: &str, value: &str) -> anyhow::Result<()> {
        sqlx::query("INSERT INTO gallery_meta (key, value) VALUES (?, ?) ON CONFLICT (key) DO NOTHING")
            .bind(key)
            .bind(value)
            .execute(&self.pool)
            .await?;
        let stored = self.meta(key).await?.unwrap_or_default();
        if stored != value {
            bail!("gallery {key} is {stored:?}, not {value:?}");
        }
        Ok(())
    }

    /// The live panorama with this image, if any.
    pub async fn live_by_sha256(&self, sha256: &str) -> anyhow::Result<Option<i64>> {
        let row = sqlx::query("SELECT id FROM panoramas WHERE image_sha256 = ? AND state = 'ready'")
            .bind(sha256)
            .fetch_optional(&self.pool)
            .await?;
        Ok(row.map(|r| r.get(0)))
    }

    /// Stores many panoramas, each with all its windows, in one transaction. Each panorama has its
    /// own savepoint, so one that fails (a unique violation) is left out and the rest commit; one
    /// whose image a live panorama (or an earlier one of the batch) already has is not stored, nor
    /// one whose reserving job was cancelled (`JobCancelled`).
    pub async fn insert_panoramas(
        &self,
        batch: &[(&NewPanorama, &[WindowInsert<'_>])],
    ) -> anyhow::Result<Vec<anyhow::Result<Inserted>>> {
        let mut tx = self.begin_write().await?;
        let body = async {
            let conn = tx.conn();
            let mut out = Vec::with_capacity(batch.len());
            for (panorama, windows) in batch {
                if let Some(id) = panorama.reserved_id {
                    let cancelled: bool = sqlx::query_scalar(
                        "SELECT EXISTS (SELECT 1 FROM ingest_jobs WHERE panorama_id = ? AND state = 'cancelled')",
                    )
                    .bind(id)
                    .fetch_one(&mut *conn)
                    .await?;
                    if cancelled {
                        out.push(Err(crate::gallery::JobCancelled(id).into()));
                        continue;
                    }
                }
                let existing = sqlx::query("SELECT id FROM panoramas WHERE image_sha256 = ? AND state = 'ready'")
                    .bind(&panorama.image_sha256)
                    .fetch_optional(&mut *conn)
                    .await?;
                if let Some(row) = existing {
                    out.push(Ok(Inserted::Existing(row.get(0))));
                    continue;
                }
                let inserted = savepoint(conn, async |conn| Self::insert_one(conn, panorama, windows).await).await?;
                out.push(inserted.map(|row| Inserted::Added(Box::new(row))));
            }
            anyhow::Ok(out)
        }
        .await;
        tx.finish(body).await
    }

    async fn insert_one(
        conn: &mut SqliteConnection,
        panorama: &NewPanorama,
        windows: &[WindowInsert<'_>],
    ) -> anyhow::Result<PanoramaRow> {
        let meta = &panorama.meta;
        let (lat, lon) = meta.position.unzip();
        let id = match panorama.reserved_id {
            Some(id) => id,
            None => allocate_panorama_id(conn).await?,
        };
        let inserted: PanoramaRow = sqlx::query_as(&format!(
            "INSERT INTO panoramas (id, external_id, lat, lon, heading_deg, captured_at, width, height, image_sha256, \
             image_path, h_coverage_deg, v_coverage_deg, state) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, 'ready') \
             RETURNING {PANORAMA_COLUMNS}"
        ))
        .bind(id)
        .bind(&meta.external_id)
        .bind(lat)
        .bind(lon)
        .bind(meta.heading_deg)
        .bind(&meta.captured_at)
        .bind(i64::from(panorama.width))
        .bind(i64::from(panorama.height))
        .bind(&panorama.image_sha256)
        .bind(&panorama.image_path)
        .bind(meta.coverage.map(|c| c.horizontal_deg))
        .bind(meta.coverage.map(|c| c.vertical_deg))
        .fetch_one(&mut *conn)
        .await
        .map_err(|e| match e.as_database_error().map(|d| d.is_unique_violation()) {
            Some(true) => ConstraintViolation("a live panorama already has this image or external id").into(),
            _ => anyhow::Error::from(e),
        })?;
        insert_head_windows(conn, inserted.id, windows).await?;
        Ok(inserted)
    }

    /// Tombstones a live panorama; false if there is none with this id.
    pub async fn tombstone(&self, id: i64) -> anyhow::Result<bool> {
        let done = sqlx::query(
            "UPDATE panoramas SET state = 'deleted', updated_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') \
             WHERE id = ? AND state = 'ready'",
        )
        .bind(id)
        .execute(&self.pool)
        .await?;
        Ok(done.rows_affected() == 1)
    }

    /// Every panorama, tombstones included, by id.
    pub async fn panoramas(&self) -> anyhow::Result<Vec<PanoramaRow>> {
        Self::panoramas_on(&mut *self.pool.acquire().await?).await
    }

    async fn panoramas_on(conn: &mut SqliteConnection) -> anyhow::Result<Vec<PanoramaRow>> {
        Ok(sqlx::query_as(&format!("SELECT {PANORAMA_COLUMNS} FROM panoramas ORDER BY id")).fetch_all(conn).await?)
    }

    /// Everything a snapshot is built from, read in one transaction, so that a writer committing
    /// meanwhile (a reader following it) cannot mix two states; with SQLite's `data_version`,
    /// which changes on this connection whenever another one commits.
    pub async fn read_state(&self) -> anyhow::Result<CatalogState> {
        let mut conn = self.pool.acquire().await?;
        sqlx::query("BEGIN").execute(&mut *conn).await?;
        let state = async {
            let started = std::time::Instant::now();
            let data_version: i64 = sqlx::query_scalar("PRAGMA data_version").fetch_one(&mut *conn).await?;
            let segments = self.segments_on(&mut conn).await?;
            let windows = Self::head_windows_on(&mut conn).await?;
            let head_read = started.elapsed();
            let (panoramas, sealed) = self.live_panoramas_on(&mut conn).await?;
            tracing::debug!(
                head_ms = head_read.as_millis(),
                panoramas_ms = (started.elapsed() - head_read).as_millis(),
                "catalog state read"
            );
            anyhow::Ok(CatalogState { data_version, segments, windows, sealed, panoramas })
        }
        .await;
        // A read transaction: ending it can only fail if the connection is gone.
        if let Err(err) = sqlx::query("COMMIT").execute(&mut *conn).await {
            conn.close_on_drop();
            return Err(state.err().unwrap_or_else(|| err.into()));
        }
        state
    }

    /// SQLite's `data_version` on the pooled connection: it changes when another connection commits.
    pub async fn data_version(&self) -> anyhow::Result<i64> {
        Ok(sqlx::query_scalar("PRAGMA data_version").fetch_one(&self.pool).await?)
    }

    /// The windows of live panoramas, by panorama and window index: the head's rows, and each sealed
    /// panorama's row range expanded to one entry per window.
    pub async fn live_windows(&self) -> anyhow::Result<Vec<WindowRow>> {
        self.live_windows_on(&mut *self.pool.acquire().await?).await
    }

    async fn live_windows_on(&self, conn: &mut SqliteConnection) -> anyhow::Result<Vec<WindowRow>> {
        let mut out = Self::head_windows_on(conn).await?;
        for range in self.sealed_ranges_on(conn).await? {
            for (i, w) in range.windows.iter().enumerate() {
                out.push(WindowRow {
                    panorama_id: range.panorama_id,
                    window_index: w.0,
                    yaw_deg: w.1,
                    fov_deg: w.2,
                    location: WindowLocation::Segment { segment_id: range.segment_id, row: range.first_row + i as u32 },
                });
            }
        }
        out.sort_by_key(|w| (w.panorama_id, w.window_index));
        Ok(out)
    }

    /// The `windows` rows of live panoramas: the head's, and any sealed window migration 0006 left
    /// there (not contiguous), which is still reported so that opening finds the inconsistency.
    async fn head_windows_on(conn: &mut SqliteConnection) -> anyhow::Result<Vec<WindowRow>> {
        let rows = sqlx::query(
            "SELECT w.panorama_id, w.window_index, w.yaw_deg, w.fov_deg, w.segment_id, w.row, w.descriptor \
             FROM windows w JOIN panoramas p ON p.id = w.panorama_id WHERE p.state = 'ready' \
             ORDER BY w.panorama_id, w.window_index",
        )
        .fetch_all(&mut *conn)
        .await?;
        rows.into_iter()
            .map(|r| {
                let segment_id: Option<i64> = r.get(4);
                let row: Option<i64> = r.get(5);
                let descriptor: Option<Vec<u8>> = r.get(6);
                let location = match (segment_id, row, descriptor) {
                    (Some(segment_id), Some(row), None) => WindowLocation::Segment { segment_id, row: row as u32 },
                    (None, None, Some(blob)) => WindowLocation::Head { descriptor: blob_to_f32s(&blob)? },
                    _ => bail!("window row is neither in a segment nor in the head"),
                };
                Ok(WindowRow {
                    panorama_id: r.get(0),
                    window_index: r.get::<i64, _>(1) as u32,
                    yaw_deg: r.get(2),
                    fov_deg: r.get(3),
                    location,
                })
            })
            .collect()
    }

    /// The live panoramas and each sealed one's row range, in one pass over one join. sqlx hands
    /// rows from its worker thread at 12-38 µs each (62,500 panoramas at 10^6 windows: 1.3-3.6 s
    /// of a reopen) where SQLite itself reads them at about 1.5, so this query runs through
    /// rusqlite on the same connection, inside the caller's transaction. It holds this task for
    /// SQLite's time (0.24 s at 10^6 windows, with the decoding). Panoramas cut into the same windows
    /// share one angle list, parsed once.
    async fn live_panoramas_on(
        &self,
        conn: &mut SqliteConnection,
    ) -> anyhow::Result<(Vec<PanoramaRow>, Vec<SealedRange>)> {
        let from = if self.has_sealed_panoramas(&mut *conn).await? {
            "s.segment_id, s.first_row, s.windows FROM panoramas p LEFT JOIN sealed_panoramas s ON s.panorama_id = p.id"
        } else {
            "NULL, NULL, NULL FROM panoramas p"
        };
        let sql = format!("SELECT {PANORAMA_COLUMNS}, {from} WHERE p.state = 'ready' ORDER BY p.id");
        let mut handle = conn.lock_handle().await?;
        // SAFETY: the lock keeps sqlx's worker off this connection until it is dropped, after the
        // statement below is finalised; a connection made from a handle does not close it.
        let db = unsafe { rusqlite::Connection::from_handle(handle.as_raw_handle().as_ptr()) }?;
        let mut statement = db.prepare(&sql)?;
        let mut rows = statement.query([])?;
        let mut parsed: HashMap<String, Vec<SealedWindowAngles>> = HashMap::new();
        let (mut panoramas, mut sealed) = (Vec::new(), Vec::new());
        while let Some(r) = rows.next()? {
            let panorama = PanoramaRow {
                id: r.get(0)?,
                external_id: r.get(1)?,
                lat: r.get(2)?,
                lon: r.get(3)?,
                heading_deg: r.get(4)?,
                captured_at: r.get(5)?,
                width: r.get(6)?,
                height: r.get(7)?,
                image_sha256: r.get(8)?,
                image_path: r.get(9)?,
                h_coverage_deg: r.get(10)?,
                v_coverage_deg: r.get(11)?,
                state: r.get(12)?,
                created_at: r.get(13)?,
                updated_at: r.get(14)?,
            };
            if let Some(segment_id) = r.get::<_, Option<i64>>(15)? {
                let json: String = r.get(17)?;
                let windows = match parsed.get(&json) {
                    Some(windows) => windows.clone(),
                    None => {
                        let windows = parse_sealed_windows(panorama.id, json.clone())?;
                        parsed.insert(json, windows.clone());
                        windows
                    }
                };
                let first_row = sealed_row(r.get(16)?, 0)?;
                sealed.push(SealedRange { panorama_id: panorama.id, segment_id, first_row, windows });
            }
            panoramas.push(panorama);
        }
        Ok((panoramas, sealed))
    }

    /// The row ranges of live sealed panoramas.
    async fn sealed_ranges_on(&self, conn: &mut SqliteConnection) -> anyhow::Result<Vec<SealedRange>> {
        if !self.has_sealed_panoramas(&mut *conn).await? {
            return Ok(Vec::new());
        }
        let rows = sqlx::query(
            "SELECT s.panorama_id, s.segment_id, s.first_row, s.windows FROM sealed_panoramas s \
             JOIN panoramas p ON p.id = s.panorama_id WHERE p.state = 'ready' ORDER BY s.panorama_id",
        )
        .fetch_all(&mut *conn)
        .await?;
        rows.into_iter()
            .map(|r| {
                let panorama_id: i64 = r.get(0);
                Ok(SealedRange {
                    panorama_id,
                    segment_id: r.get(1),
                    first_row: sealed_row(r.get(2), 0)?,
                    windows: parse_sealed_windows(panorama_id, r.get(3))?,
                })
            })
            .collect()
    }

    pub async fn segments(&self) -> anyhow::Result<Vec<SegmentRow>> {
        self.segments_on(&mut *self.pool.acquire().await?).await
    }

    async fn segments_on(&self, conn: &mut SqliteConnection) -> anyhow::Result<Vec<SegmentRow>> {
        let sql = if self.has_checksums {
            "SELECT id, file, ann_dir, row_count, file_sha256, ann_sha256 FROM segments ORDER BY id"
        } else {
            "SELECT id, file, ann_dir, row_count, NULL AS file_sha256, NULL AS ann_sha256 FROM segments ORDER BY id"
        };
        Ok(sqlx::query_as(sql).fetch_all(conn).await?)
    }

    /// Records a segment's checksums (after a seal, a repaired graph, or for a gallery sealed
    /// before they were kept).
    pub async fn set_segment_checksums(
        &self,
        id: i64,
        file_sha256: &str,
        ann_sha256: Option<&str>,
    ) -> anyhow::Result<()> {
        sqlx::query("UPDATE segments SET file_sha256 = ?, ann_sha256 = ? WHERE id = ?")
            .bind(file_sha256)
            .bind(ann_sha256)
            .bind(id)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// The file's pages and how many of them are free.
    pub async fn page_counts(&self) -> anyhow::Result<(i64, i64)> {
        let mut conn = self.pool.acquire().await?;
        let pages: i64 = sqlx::query_scalar("PRAGMA page_count").fetch_one(&mut *conn).await?;
        let free: i64 = sqlx::query_scalar("PRAGMA freelist_count").fetch_one(&mut *conn).await?;
        Ok((pages, free))
    }

    /// Makes the catalog look like one sealed before checksums were kept.
    #[cfg(test)]
    pub async fn forget_checksums(&self) -> anyhow::Result<()> {
        sqlx::query("UPDATE segments SET file_sha256 = NULL, ann_sha256 = NULL").execute(&self.pool).await?;
        Ok(())
    }

    /// Every window stored in segment `id`, live or tombstoned, by row.
    pub async fn segment_windows(&self, id: i64) -> anyhow::Result<Vec<SegmentWindow>> {
        let rows = sqlx::query(
            "SELECT w.panorama_id, w.window_index, w.row, p.state = 'ready' FROM windows w \
             JOIN panoramas p ON p.id = w.panorama_id WHERE w.segment_id = ?",
        )
        .bind(id)
        .fetch_all(&self.pool)
        .await?;
        let mut out: Vec<SegmentWindow> = rows
            .into_iter()
            .map(|r| SegmentWindow {
                panorama_id: r.get(0),
                window_index: r.get::<i64, _>(1) as u32,
                row: r.get::<i64, _>(2) as u32,
                live: r.get(3),
            })
            .collect();
        let sealed = if self.has_sealed_panoramas(&self.pool).await? {
            sqlx::query(
                "SELECT s.panorama_id, s.first_row, s.windows, p.state = 'ready' FROM sealed_panoramas s \
                 JOIN panoramas p ON p.id = s.panorama_id WHERE s.segment_id = ?",
            )
            .bind(id)
            .fetch_all(&self.pool)
            .await?
        } else {
            Vec::new()
        };
        for r in sealed {
            let (panorama_id, first_row, live): (i64, i64, bool) = (r.get(0), r.get(1), r.get(3));
            for (i, w) in parse_sealed_windows(panorama_id, r.get(2))?.into_iter().enumerate() {
                out.push(SegmentWindow { panorama_id, window_index: w.0, row: sealed_row(first_row, i)?, live });
            }
        }
        out.sort_by_key(|w| w.row);
        Ok(out)
    }

    /// Replaces every window of a panorama with `windows` in the head (their descriptors inline),
    /// in one transaction: how repair restores a panorama whose segment was damaged.
    pub async fn replace_windows_in_head(&self, panorama_id: i64, windows: &[WindowInsert<'_>]) -> anyhow::Result<()> {
        let mut tx = self.begin_write().await?;
        let body = async {
            let conn = tx.conn();
            sqlx::query("DELETE FROM windows WHERE panorama_id = ?").bind(panorama_id).execute(&mut *conn).await?;
            sqlx::query("DELETE FROM sealed_panoramas WHERE panorama_id = ?")
                .bind(panorama_id)
                .execute(&mut *conn)
                .await?;
            insert_head_windows(conn, panorama_id, windows).await?;
            anyhow::Ok(())
        }
        .await;
        tx.finish(body).await
    }

    /// Drops a damaged segment whose live panoramas have been moved out: the windows still in it
    /// (of tombstones, and of panoramas that could not be restored, which become tombstones), the
    /// tombstones left without windows, and its row, in one transaction. Returns the panoramas removed.
    pub async fn drop_segment(&self, id: i64) -> anyhow::Result<Vec<PanoramaRow>> {
        let mut tx = self.begin_write().await?;
        let body = async {
            let conn = tx.conn();
            sqlx::query(
                "UPDATE panoramas SET state = 'deleted', updated_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') \
                 WHERE state = 'ready' AND (id IN (SELECT panorama_id FROM windows WHERE segment_id = ?1) \
                 OR id IN (SELECT panorama_id FROM sealed_panoramas WHERE segment_id = ?1))",
            )
            .bind(id)
            .execute(&mut *conn)
            .await?;
            sqlx::query("DELETE FROM windows WHERE segment_id = ?").bind(id).execute(&mut *conn).await?;
            sqlx::query("DELETE FROM sealed_panoramas WHERE segment_id = ?").bind(id).execute(&mut *conn).await?;
            let gone: Vec<PanoramaRow> = sqlx::query_as(&format!(
                "SELECT {PANORAMA_COLUMNS} FROM panoramas p WHERE state = 'deleted' AND NOT EXISTS \
                 (SELECT 1 FROM windows w WHERE w.panorama_id = p.id) AND NOT EXISTS \
                 (SELECT 1 FROM sealed_panoramas s WHERE s.panorama_id = p.id)"
            ))
            .fetch_all(&mut *conn)
            .await?;
            purge(conn, &gone.iter().map(|p| p.id).collect::<Vec<_>>()).await?;
            sqlx::query("DELETE FROM segments WHERE id = ?").bind(id).execute(&mut *conn).await?;
            anyhow::Ok(gone)
        }
        .await;
        tx.finish(body).await
    }

    /// Tombstones a live panorama that cannot be restored (its stored image is gone or damaged).
    pub async fn tombstone_lost(&self, id: i64) -> anyhow::Result<()> {
        self.tombstone(id).await.map(|_| ())
    }

    /// Publishes a written segment: registers it, records each panorama's row range (one catalog row
    /// per panorama), and drops the head's window rows, in one transaction. Each panorama's windows
    /// must be consecutive rows, in window order. `retired` segments (compaction's inputs) and purged
    /// tombstones go in the same transaction.
    pub async fn publish_segment(
        &self,
        file: &str,
        ann_dir: Option<&str>,
        checksums: (&str, Option<&str>),
        rows: &[RowAssignment],
        retired: &[i64],
        purged_panoramas: &[i64],
    ) -> anyhow::Result<i64> {
        let mut tx = self.begin_write().await?;
        let body = async {
            let conn = tx.conn();
            let segment_id: i64 = sqlx::query(
                "INSERT INTO segments (file, ann_dir, row_count, file_sha256, ann_sha256) VALUES (?, ?, ?, ?, ?) \
                     RETURNING id",
            )
            .bind(file)
            .bind(ann_dir)
            .bind(rows.len() as i64)
            .bind(checksums.0)
            .bind(checksums.1)
            .fetch_one(&mut *conn)
            .await?
            .get(0);
            for group in rows.chunk_by(|a, b| a.panorama_id == b.panorama_id) {
                publish_panorama(conn, segment_id, group).await?;
            }
            purge(conn, purged_panoramas).await?;
            retire(conn, retired).await?;
            anyhow::Ok(segment_id)
        }
        .await;
        let segment_id = tx.finish(body).await?;
        // Committed already, so a failure here (a full disk) must not report the seal as failed.
        if let Err(err) = self.shrink_after_seal().await {
            tracing::warn!(error = %format!("{err:#}"), "shrinking the catalog after sealing failed");
        }
        Ok(segment_id)
    }

    /// The sealed head's descriptor pages are free now. Where they are most of the file it is
    /// rewritten: `VACUUM` costs the live pages (2.5 s after a head of 500,000 windows), where
    /// `incremental_vacuum` unlinks free pages one at a time (20 s for the same head). Otherwise
    /// they stay free for the next head to fill, so the file holds at most about twice its live
    /// pages.
    async fn shrink_after_seal(&self) -> anyhow::Result<()> {
        let (pages, free) = self.page_counts().await?;
        if free * 2 <= pages {
            return Ok(());
        }
        let started = std::time::Instant::now();
        sqlx::query("VACUUM").execute(&self.pool).await?;
        tracing::debug!(pages, free, ms = started.elapsed().as_millis(), "catalog vacuumed after a seal");
        Ok(())
    }

    /// Drops segments that no window uses any more, with the tombstones `purged_panoramas`.
    pub async fn retire_segments(&self, retired: &[i64], purged_panoramas: &[i64]) -> anyhow::Result<()> {
        let mut tx = self.begin_write().await?;
        let body = async {
            purge(tx.conn(), purged_panoramas).await?;
            retire(tx.conn(), retired).await
        }
        .await;
        tx.finish(body).await
    }

    /// Tombstones with no rows outside the segments `retired` (in other segments or the head): what
    /// retiring those segments leaves without any row, so it purges them.
    pub async fn tombstones_only_in(&self, retired: &[i64]) -> anyhow::Result<Vec<PanoramaRow>> {
        Ok(sqlx::query_as(&format!(
            "SELECT {PANORAMA_COLUMNS} FROM panoramas p WHERE state = 'deleted' \
             AND NOT EXISTS (SELECT 1 FROM sealed_panoramas s WHERE s.panorama_id = p.id \
                 AND s.segment_id NOT IN (SELECT value FROM json_each(?1))) \
             AND NOT EXISTS (SELECT 1 FROM windows w WHERE w.panorama_id = p.id \
                 AND (w.segment_id IS NULL OR w.segment_id NOT IN (SELECT value FROM json_each(?1))))"
        ))
        .bind(serde_json::to_string(retired)?)
        .fetch_all(&self.pool)
        .await?)
    }

    /// Removes tombstoned panoramas that hold no segment rows any more (they were in the head).
    pub async fn purge_head_tombstones(&self) -> anyhow::Result<Vec<PanoramaRow>> {
        let mut tx = self.begin_write().await?;
        let body = async {
            let gone: Vec<PanoramaRow> = sqlx::query_as(&format!(
                "SELECT {PANORAMA_COLUMNS} FROM panoramas p WHERE state = 'deleted' AND NOT EXISTS \
                 (SELECT 1 FROM windows w WHERE w.panorama_id = p.id AND w.segment_id IS NOT NULL) AND NOT EXISTS \
                 (SELECT 1 FROM sealed_panoramas s WHERE s.panorama_id = p.id)"
            ))
            .fetch_all(tx.conn())
            .await?;
            purge(tx.conn(), &gone.iter().map(|p| p.id).collect::<Vec<_>>()).await?;
            anyhow::Ok(gone)
        }
        .await;
        tx.finish(body).await
    }

    /// Runs SQLite's own consistency check.
    pub async fn integrity_check(&self) -> anyhow::Result<Vec<String>> {
        let rows = sqlx::query("PRAGMA integrity_check").fetch_all(&self.pool).await?;
        Ok(rows.into_iter().map(|r| r.get::<String, _>(0)).filter(|s| s != "ok").collect())
    }

    /// Copies every row of the damaged catalog at `damaged` that SQLite can still read into this
    /// (fresh, migrated) one, table by table in rowid ranges; a range that fails is halved until
    /// the unreadable rows are single ones, which are counted and skipped. Windows whose panorama
    /// was lost are dropped. Returns the rows lost per table.
    pub async fn salvage_from(&self, damaged: &Path) -> anyhow::Result<Vec<(String, u64)>> {
        let mut conn = self.pool.acquire().await?;
        // Rows are copied before the rows they refer to may be; orphans are removed at the end.
        sqlx::query("PRAGMA foreign_keys = OFF").execute(&mut *conn).await?;
        sqlx::query("ATTACH DATABASE ? AS old")
            .bind(damaged.to_string_lossy().into_owned())
            .execute(&mut *conn)
            .await
            .context("the damaged catalog's schema cannot be read, so none of its rows can be copied")?;
        let mut lost = Vec::new();
        for table in ["gallery_meta", "panoramas", "segments", "windows", "sealed_panoramas", "ingest_jobs"] {
            let old_columns: Vec<String> =
                match sqlx::query_scalar(&format!("SELECT name FROM pragma_table_info('{table}', 'old')"))
                    .fetch_all(&mut *conn)
                    .await
                {
                    Ok(columns) => columns,
                    Err(err) => {
                        tracing::warn!(table, %err, "the damaged catalog's table cannot be read at all");
                        Vec::new()
                    }
                };
            let new_columns: Vec<String> =
                sqlx::query_scalar(&format!("SELECT name FROM pragma_table_info('{table}', 'main')"))
                    .fetch_all(&mut *conn)
                    .await?;
            let columns: Vec<&String> = new_columns.iter().filter(|c| old_columns.contains(c)).collect();
            if columns.is_empty() {
                lost.push((table.to_string(), 0));
                continue;
            }
            let list = columns.iter().map(|c| format!("\"{c}\"")).collect::<Vec<_>>().join(", ");
            let sql = format!(
                "INSERT OR IGNORE INTO main.{table} ({list}) SELECT {list} FROM old.{table} WHERE rowid BETWEEN ? AND ?"
            );
            // Past a damaged last page the maximum may be unreadable: fall back to a generous bound.
            let max: i64 = match sqlx::query_scalar::<_, Option<i64>>(&format!("SELECT max(rowid) FROM old.{table}"))
                .fetch_one(&mut *conn)
                .await
            {
                Ok(max) => max.unwrap_or(0),
                Err(_) => 1 << 16,
            };
            let mut ranges = vec![(1i64, max)];
            let mut table_lost = 0u64;
            // Single-row reads of a damaged region are bounded, so a lost tail cannot take forever.
            let mut single_reads = 0u32;
            while let Some((lo, hi)) = ranges.pop() {
                if lo > hi {
                    continue;
                }
                match sqlx::query(&sql).bind(lo).bind(hi).execute(&mut *conn).await {
                    Ok(_) => {}
                    Err(_) if lo == hi => {
                        table_lost += 1;
                        single_reads += 1;
                    }
                    Err(_) => {
                        if single_reads > 100_000 {
                            table_lost += (hi - lo + 1) as u64;
                            continue;
                        }
                        let mid = lo + (hi - lo) / 2;
                        ranges.push((mid + 1, hi));
                        ranges.push((lo, mid));
                    }
                }
            }
            lost.push((table.to_string(), table_lost));
        }
        sqlx::query("DELETE FROM main.windows WHERE panorama_id NOT IN (SELECT id FROM main.panoramas)")
            .execute(&mut *conn)
            .await?;
        sqlx::query(
            "DELETE FROM main.sealed_panoramas WHERE panorama_id NOT IN (SELECT id FROM main.panoramas) \
             OR segment_id NOT IN (SELECT id FROM main.segments)",
        )
        .execute(&mut *conn)
        .await?;
        sqlx::query("DETACH DATABASE old").execute(&mut *conn).await?;
        sqlx::query("PRAGMA foreign_keys = ON").execute(&mut *conn).await?;
        let settings: i64 =
            sqlx::query_scalar("SELECT count(*) FROM gallery_meta WHERE key = 'encoder'").fetch_one(&mut *conn).await?;
        if settings == 0 {
            bail!("the damaged catalog's build settings (encoder, windows) cannot be read");
        }
        Ok(lost)
    }

    /// SQLite's quicker check (every page and b-tree, not the indexes' contents), run at open.
    pub async fn quick_check(&self) -> anyhow::Result<Vec<String>> {
        let rows = sqlx::query("PRAGMA quick_check").fetch_all(&self.pool).await?;
        Ok(rows.into_iter().map(|r| r.get::<String, _>(0)).filter(|s| s != "ok").collect())
    }
}

async fn retire(conn: &mut SqliteConnection, segments: &[i64]) -> anyhow::Result<()> {
    for id in segments {
        let left: i64 = sqlx::query(
            "SELECT (SELECT count(*) FROM windows WHERE segment_id = ?1) + \
             coalesce((SELECT sum(row_count) FROM sealed_panoramas WHERE segment_id = ?1), 0)",
        )
        .bind(id)
        .fetch_one(&mut *conn)
        .await?
        .get(0);
        if left != 0 {
            bail!("segment {id} still holds {left} windows; it cannot be retired");
        }
        sqlx::query("DELETE FROM segments WHERE id = ?").bind(id).execute(&mut *conn).await?;
    }
    Ok(())
}

async fn purge(conn: &mut SqliteConnection, panoramas: &[i64]) -> anyhow::Result<()> {
    for id in panoramas {
        sqlx::query("DELETE FROM windows WHERE panorama_id = ?").bind(id).execute(&mut *conn).await?;
        sqlx::query("DELETE FROM sealed_panoramas WHERE panorama_id = ?").bind(id).execute(&mut *conn).await?;
        sqlx::query("DELETE FROM panoramas WHERE id = ? AND state = 'deleted'").bind(id).execute(&mut *conn).await?;
    }
    Ok(())
}

/// Records where one panorama's windows went in segment `segment_id`: their angles come from the
/// head's rows (a seal), which are dropped, or from its earlier range (a compaction).
async fn publish_panorama(conn: &mut SqliteConnection, segment_id: i64, rows: &[RowAssignment]) -> anyhow::Result<()> {
    let panorama_id = rows[0].panorama_id;
    if rows.iter().enumerate().any(|(i, a)| a.row != rows[0].row + i as u32) {
        bail!("the windows of panorama {panorama_id} are not consecutive rows of the new segment");
    }
    let head: Vec<(i64, f64, f64)> = sqlx::query_as(
        "SELECT window_index, yaw_deg, fov_deg FROM windows WHERE panorama_id = ? AND segment_id IS NULL \
         ORDER BY window_index",
    )
    .bind(panorama_id)
    .fetch_all(&mut *conn)
    .await?;
    let windows: Vec<SealedWindowAngles> = if head.is_empty() {
        let stored: Option<String> = sqlx::query_scalar("SELECT windows FROM sealed_panoramas WHERE panorama_id = ?")
            .bind(panorama_id)
            .fetch_optional(&mut *conn)
            .await?;
        let stored = stored.with_context(|| format!("panorama {panorama_id} vanished while sealing"))?;
        parse_sealed_windows(panorama_id, stored)?
    } else {
        sqlx::query("DELETE FROM windows WHERE panorama_id = ?").bind(panorama_id).execute(&mut *conn).await?;
        head.into_iter().map(|(index, yaw, fov)| (index as u32, yaw, fov)).collect()
    };
    if !windows.iter().map(|w| w.0).eq(rows.iter().map(|a| a.window_index)) {
        bail!("the windows of panorama {panorama_id} changed while sealing");
    }
    sqlx::query(
        "INSERT INTO sealed_panoramas (panorama_id, segment_id, first_row, row_count, windows) VALUES (?, ?, ?, ?, ?) \
         ON CONFLICT (panorama_id) DO UPDATE SET segment_id = excluded.segment_id, first_row = excluded.first_row, \
         row_count = excluded.row_count, windows = excluded.windows",
    )
    .bind(panorama_id)
    .bind(segment_id)
    .bind(i64::from(rows[0].row))
    .bind(rows.len() as i64)
    .bind(serde_json::to_string(&windows)?)
    .execute(&mut *conn)
    .await?;
    Ok(())
}

/// A sealed window's (index, yaw, FoV), as `sealed_panoramas.windows` lists them (in row order).
pub type SealedWindowAngles = (u32, f64, f64);

fn parse_sealed_windows(panorama_id: i64, json: String) -> anyhow::Result<Vec<SealedWindowAngles>> {
    serde_json::from_str(&json).with_context(|| format!("the sealed windows of panorama {panorama_id}"))
}

fn sealed_row(first_row: i64, offset: usize) -> anyhow::Result<u32> {
    Ok(u32::try_from(first_row + offset as i64)?)
}

/// A panorama id never used before: above every panorama, every job's reservation and every id
/// handed out earlier (compaction purges tombstones, so the maximum alone could go back down).
async fn allocate_panorama_id(conn: &mut SqliteConnection) -> anyhow::Result<i64> {
    let id: i64 = sqlx::query_scalar(
        "SELECT 1 + max(coalesce((SELECT max(id) FROM panoramas), 0), \
         coalesce((SELECT max(panorama_id) FROM ingest_jobs), 0), \
         coalesce((SELECT CAST(value AS INTEGER) FROM gallery_meta WHERE key = 'last_panorama_id'), 0))",
    )
    .fetch_one(&mut *conn)
    .await?;
    sqlx::query(
        "INSERT INTO gallery_meta (key, value) VALUES ('last_panorama_id', ?) \
         ON CONFLICT (key) DO UPDATE SET value = excluded.value",
    )
    .bind(id.to_string())
    .execute(&mut *conn)
    .await?;
    Ok(id)
}

/// Windows bound into one INSERT: 5 parameters each, far under SQLite's 32,766.
const WINDOWS_PER_INSERT: usize = 64;

/// Inserts a panorama's head windows, their descriptors inline, one statement per chunk of
/// windows: sqlx's round trip to its worker thread, not SQLite, was most of a window's cost
/// (adds of 10^6 windows 117 s instead of 141).
async fn insert_head_windows(
    conn: &mut SqliteConnection,
    panorama_id: i64,
    windows: &[WindowInsert<'_>],
) -> anyhow::Result<()> {
    for chunk in windows.chunks(WINDOWS_PER_INSERT) {
        let mut sql =
            String::from("INSERT INTO windows (panorama_id, window_index, yaw_deg, fov_deg, descriptor) VALUES ");
        sql.push_str(&vec!["(?, ?, ?, ?, ?)"; chunk.len()].join(", "));
        let mut insert = sqlx::query(&sql);
        for &(index, yaw, fov, descriptor) in chunk {
            insert = insert.bind(panorama_id).bind(i64::from(index)).bind(yaw).bind(fov).bind(f32s_to_blob(descriptor));
        }
        insert.execute(&mut *conn).await?;
    }
    Ok(())
}

fn f32s_to_blob(values: &[f32]) -> Vec<u8> {
    let mut blob = Vec::with_capacity(values.len() * 4);
    for v in values {
        blob.extend_from_slice(&v.to_le_bytes());
    }
    blob
}

fn blob_to_f32s(blob: &[u8]) -> anyhow::Result<Vec<f32>> {
    if !blob.len().is_multiple_of(4) {
        bail!("descriptor blob of {} bytes is not a whole number of f32s", blob.len());
    }
    Ok(blob.chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes"))).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn head_descriptors(state: &CatalogState, panorama_id: i64) -> Vec<(u32, f64, f64, Vec<f32>)> {
        state
            .windows
            .iter()
            .filter(|w| w.panorama_id == panorama_id)
            .map(|w| match &w.location {
                WindowLocation::Head { descriptor } => (w.window_index, w.yaw_deg, w.fov_deg, descriptor.clone()),
                WindowLocation::Segment { .. } => panic!("a head window was stored as sealed"),
            })
            .collect()
    }

    /// Windows are inserted several to a statement: a panorama with more than one statement's
    /// worth must come back whole, in order and bit for bit, when inserted and when replaced.
    #[tokio::test]
    async fn head_windows_spanning_several_statements_come_back_whole_and_in_order() {
        let dir = tempfile::tempdir().unwrap();
        let catalog = Catalog::open(&dir.path().join("catalog.sqlite"), true).await.unwrap();
        let windows_of = |n: usize, salt: f32| -> Vec<(u32, f64, f64, Vec<f32>)> {
            (0..n)
                .map(|i| {
                    let yaw = i as f64 * 360.0 / n as f64 + 1e-9;
                    (
                        i as u32,
                        yaw,
                        60.0 + i as f64 * 0.25,
                        (0..7).map(|d| salt + i as f32 * 0.1 - d as f32 / 3.0).collect(),
                    )
                })
                .collect()
        };
        let long = windows_of(2 * WINDOWS_PER_INSERT + 3, 0.5);
        let panorama = NewPanorama {
            meta: PanoramaMeta::default(),
            width: 2048,
            height: 1024,
            image_sha256: "a".repeat(64),
            image_path: "images/a.bin".into(),
            reserved_id: None,
        };
        let refs: Vec<WindowInsert<'_>> = long.iter().map(|(i, y, f, d)| (*i, *y, *f, d.as_slice())).collect();
        let inserted = catalog.insert_panoramas(&[(&panorama, &refs)]).await.unwrap();
        let Ok(Inserted::Added(row)) = &inserted[0] else { panic!("not added: {:?}", inserted[0].as_ref().err()) };
        let state = catalog.read_state().await.unwrap();
        assert_eq!(head_descriptors(&state, row.id), long);

        let replacement = windows_of(WINDOWS_PER_INSERT + 1, -2.0);
        let refs: Vec<WindowInsert<'_>> = replacement.iter().map(|(i, y, f, d)| (*i, *y, *f, d.as_slice())).collect();
        catalog.replace_windows_in_head(row.id, &refs).await.unwrap();
        let state = catalog.read_state().await.unwrap();
        assert_eq!(head_descriptors(&state, row.id), replacement);
    }
}
