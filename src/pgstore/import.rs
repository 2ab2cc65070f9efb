//! A whole gallery written into an empty Postgres gallery in one transaction, for `panoloc gallery
//! migrate`: other nodes see none of it until it commits, and a failure at any point (a killed
//! process too: the server rolls back an open transaction when its connection drops) leaves the
//! database as it was, its settings included.
//!
//! The tables are locked against other writers for the whole import (readers go on, and see the
//! empty gallery), so the emptiness checked at the start still holds at the commit. Windows go in
//! by binary COPY, a batch at a time; the ANN index is built once over all of them at the end,
//! which is faster than growing it row by row as ingest does.

use anyhow::{Context, bail, ensure};
use serde::Serialize;
use sqlx::{PgPool, Postgres, Row, Transaction};

use super::{
    CALIBRATION, CONFIG, DIM, Inserted, LOCAL_LAYOUT, PgOptions, WINDOW_ENCODING, bump_generation, check_local,
    connect, copy, fix_dimension, insert_panorama, redacted, store_local_features,
};
use crate::gallery::{GalleryConfig, IndexedPanorama, LocalLayout, check_panorama};

/// How long the import waits for another writer's locks before it gives up.
const LOCK_TIMEOUT: &str = "10s";

/// What an import wrote, once committed.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct ImportReport {
    pub panoramas: usize,
    pub windows: usize,
    /// The stored images' bytes.
    pub image_bytes: u64,
}

/// An import in progress: one open transaction on its own connection.
pub struct PgImport {
    pool: PgPool,
    tx: Transaction<'static, Postgres>,
    config: GalleryConfig,
    dim: Option<usize>,
    local: Option<LocalLayout>,
    max_id: i64,
    report: ImportReport,
}

impl PgImport {
    /// Starts an import of a gallery built as `config` into the database at `url`. Refuses a
    /// database whose gallery has other settings, or that holds anything at all: a panorama
    /// (tombstones included), an image, an ingest job, a calibration or a window encoding.
    pub async fn begin(url: &str, config: &GalleryConfig, options: &PgOptions) -> anyhow::Result<Self> {
        config.windows.validate()?;
        let pool = connect(url, options).await?;
        let mut tx = pool.begin().await?;
        // A bulk load by an administrator: building the index over a large gallery takes longer
        // than the service's per-statement limit.
        sqlx::query("SET LOCAL statement_timeout = 0").execute(&mut *tx).await?;
        sqlx::query(&format!("SET LOCAL lock_timeout = '{LOCK_TIMEOUT}'")).execute(&mut *tx).await?;
        sqlx::query(
            "LOCK TABLE gallery_meta, panoramas, windows, images, ingest_jobs, local_features IN EXCLUSIVE MODE",
        )
        .execute(&mut *tx)
        .await
        .with_context(|| format!("locking the gallery tables of {} (another writer is busy?)", redacted(url)))?;
        let stored: Option<String> = sqlx::query_scalar("SELECT value FROM gallery_meta WHERE key = $1")
            .bind(CONFIG)
            .fetch_optional(&mut *tx)
            .await?;
        if let Some(json) = stored {
            let stored: GalleryConfig = serde_json::from_str(&json).context("the stored gallery config")?;
            ensure!(
                &stored == config,
                "refusing to migrate: the gallery in {} was built with encoder {} and windows {}, the source with \
                 encoder {} and windows {}; migrate into an empty database",
                redacted(url),
                stored.encoder,
                serde_json::to_string(&stored.windows)?,
                config.encoder,
                serde_json::to_string(&config.windows)?
            );
        }
        let held = sqlx::query(
            "SELECT (SELECT count(*) FROM panoramas) AS panoramas, (SELECT count(*) FROM images) AS images, \
             (SELECT count(*) FROM ingest_jobs) AS jobs, \
             (SELECT count(*) FROM gallery_meta WHERE key IN ($1, $2, $3, $4)) AS settings",
        )
        .bind(CALIBRATION)
        .bind(WINDOW_ENCODING)
        .bind(DIM)
        .bind(LOCAL_LAYOUT)
        .fetch_one(&mut *tx)
        .await?;
        let count = |column: &str| held.try_get::<i64, _>(column);
        let (panoramas, images, jobs, settings) =
            (count("panoramas")?, count("images")?, count("jobs")?, count("settings")?);
        if panoramas + images + jobs + settings > 0 {
            bail!(
                "refusing to migrate: {} is not empty ({panoramas} panoramas, tombstones included; {images} images; \
                 {jobs} ingest jobs; {settings} settings among calibration, window encoding, descriptor length and local \
                 features); migrate \
                 into an empty database",
                redacted(url)
            );
        }
        sqlx::query("INSERT INTO gallery_meta (key, value) VALUES ($1, $2) ON CONFLICT (key) DO NOTHING")
            .bind(CONFIG)
            .bind(serde_json::to_string(config)?)
            .execute(&mut *tx)
            .await?;
        Ok(Self {
            pool,
            tx,
            config: config.clone(),
            dim: None,
            local: None,
            max_id: 0,
            report: ImportReport::default(),
        })
    }

    /// Adds a batch, each panorama under the id it had in its source (`reserved_id`, required),
    /// with its image and its windows (one COPY for the batch). Anything a store would refuse (a
    /// duplicate image or external id, windows off the plan) fails the import: it is a copy, so
    /// nothing may be left out.
    pub async fn add(&mut self, batch: &[IndexedPanorama<'_>]) -> anyhow::Result<()> {
        let mut rows = copy::WindowRows::default();
        for p in batch {
            let id = p.reserved_id.context("an imported panorama keeps its id: reserved_id is required")?;
            check_panorama(p, &self.config, self.dim)
                .and_then(|()| check_local(p, self.local.as_ref()))
                .with_context(|| format!("panorama {id}"))?;
            self.dim = self.dim.or_else(|| p.descriptors.first().map(Vec::len));
            match insert_panorama(&mut self.tx, p).await.with_context(|| format!("panorama {id}"))? {
                Inserted::Added(record) => ensure!(record.id == id, "panorama {id} was stored as {}", record.id),
                Inserted::Duplicate(other) => bail!("panorama {id}: panorama {other} has its id or image already"),
                Inserted::Refused(err) => return Err(err.context(format!("panorama {id}"))),
            }
            for (window, descriptor) in p.windows.iter().zip(p.descriptors) {
                rows.push(id, window, descriptor)?;
            }
            if let Some(blob) = p.local_features {
                store_local_features(&mut self.tx, id, blob).await?;
            }
            self.max_id = self.max_id.max(id);
            self.report.panoramas += 1;
            self.report.windows += p.windows.len();
            self.report.image_bytes += p.image_bytes.len() as u64;
        }
        if !batch.is_empty() {
            let mut copy = self.tx.copy_in_raw(copy::COPY_WINDOWS).await?;
            copy.send(rows.finish()).await?;
            copy.finish().await.context("copying the windows in")?;
        }
        Ok(())
    }

    /// The gallery's confidence calibration (JSON), as the source kept it.
    pub async fn set_calibration(&mut self, json: &str) -> anyhow::Result<()> {
        self.set_meta(CALIBRATION, json).await
    }

    /// What the source's local features are; set before the panoramas that carry them.
    pub async fn set_local_layout(&mut self, layout: &LocalLayout) -> anyhow::Result<()> {
        self.set_meta(LOCAL_LAYOUT, &serde_json::to_string(layout)?).await?;
        self.local = Some(layout.clone());
        Ok(())
    }

    /// How the source's windows were encoded (`per-window` or `shared-map`).
    pub async fn set_window_encoding(&mut self, encoding: &str) -> anyhow::Result<()> {
        self.set_meta(WINDOW_ENCODING, encoding).await
    }

    async fn set_meta(&mut self, key: &str, value: &str) -> anyhow::Result<()> {
        sqlx::query("INSERT INTO gallery_meta (key, value) VALUES ($1, $2)")
            .bind(key)
            .bind(value)
            .execute(&mut *self.tx)
            .await?;
        Ok(())
    }

    /// Builds the ANN index over every window, moves the id sequence past the imported ids (so
    /// later ingests take fresh ones), bumps the write counter (other nodes reload their view),
    /// and commits: the whole gallery appears at once.
    pub async fn commit(mut self) -> anyhow::Result<ImportReport> {
        if let Some(dim) = self.dim {
            crate::phase::mark("pg.import_index");
            fix_dimension(&mut self.tx, dim).await.context("building the ANN index")?;
        }
        if self.max_id > 0 {
            sqlx::query("SELECT setval('panorama_ids', GREATEST($1, (SELECT last_value FROM panorama_ids)))")
                .bind(self.max_id)
                .execute(&mut *self.tx)
                .await?;
        }
        bump_generation(&mut self.tx).await?;
        self.tx.commit().await.context("committing the import")?;
        self.pool.close().await;
        Ok(self.report)
    }

    /// Rolls the import back: the database is as it was before [`PgImport::begin`].
    pub async fn abort(self) -> anyhow::Result<()> {
        self.tx.rollback().await?;
        self.pool.close().await;
        Ok(())
    }
}
