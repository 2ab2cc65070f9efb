//! Ingest jobs: uploads the admin API has acknowledged, indexed in the background.
//!
//! An upload is acknowledged only after its image is on disk (durably, where the panorama will keep
//! it) and its job row has committed, so a crash never loses an acknowledged upload: on restart every
//! `queued` job is indexed again. The job reserves the panorama's id at upload time, so the id the
//! client got back is the id the panorama will have, and indexing a job twice (a crash between the
//! panorama's commit and the job's) finds the panorama already there.

use serde::Serialize;
use sqlx::Row;

use super::Gallery;
use super::catalog::{Catalog, PanoramaMeta, allocate_panorama_id};

/// Where a job stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum JobState {
    /// Stored, waiting for (or in) indexing.
    Queued,
    /// The panorama is searchable (or was, until deleted).
    Done,
    /// Indexing failed; `error` says why. Re-posting the image starts a new job.
    Failed,
    /// The panorama was deleted before it was indexed.
    Cancelled,
}

impl JobState {
    fn parse(s: &str) -> anyhow::Result<Self> {
        Ok(match s {
            "queued" => Self::Queued,
            "done" => Self::Done,
            "failed" => Self::Failed,
            "cancelled" => Self::Cancelled,
            other => anyhow::bail!("unknown job state {other:?}"),
        })
    }
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct IngestJob {
    pub id: i64,
    pub panorama_id: i64,
    pub state: JobState,
    #[serde(skip)]
    pub meta: PanoramaMeta,
    pub image_sha256: String,
    /// Relative to the gallery directory.
    #[serde(skip)]
    pub image_path: String,
    pub error: Option<String>,
    pub created_at: String,
    pub updated_at: String,
}

/// An upload as the API received it; the bytes are stored unchanged.
pub struct Upload<'a> {
    pub meta: PanoramaMeta,
    pub image_bytes: &'a [u8],
    pub image_extension: &'a str,
    pub image_sha256: String,
}

const JOB_COLUMNS: &str = "id, panorama_id, state, external_id, lat, lon, heading_deg, captured_at, image_sha256, \
     image_path, error, created_at, updated_at";

fn job_from_row(row: &sqlx::sqlite::SqliteRow) -> anyhow::Result<IngestJob> {
    let lat: Option<f64> = row.try_get("lat")?;
    let lon: Option<f64> = row.try_get("lon")?;
    Ok(IngestJob {
        id: row.try_get("id")?,
        panorama_id: row.try_get("panorama_id")?,
        state: JobState::parse(row.try_get("state")?)?,
        meta: PanoramaMeta {
            external_id: row.try_get("external_id")?,
            position: lat.zip(lon),
            heading_deg: row.try_get("heading_deg")?,
            captured_at: row.try_get("captured_at")?,
            coverage: None,
        },
        image_sha256: row.try_get("image_sha256")?,
        image_path: row.try_get("image_path")?,
        error: row.try_get("error")?,
        created_at: row.try_get("created_at")?,
        updated_at: row.try_get("updated_at")?,
    })
}

/// The stored images of queued jobs: not yet named by a panorama, but not garbage either.
pub(super) async fn queued_images(catalog: &Catalog) -> anyhow::Result<Vec<String>> {
    let rows =
        sqlx::query("SELECT image_path FROM ingest_jobs WHERE state = 'queued'").fetch_all(catalog.pool()).await?;
    Ok(rows.iter().map(|r| r.get(0)).collect())
}

async fn job_where(catalog: &Catalog, condition: &str, value: i64) -> anyhow::Result<Option<IngestJob>> {
    let row = sqlx::query(&format!("SELECT {JOB_COLUMNS} FROM ingest_jobs WHERE {condition} = ?"))
        .bind(value)
        .fetch_optional(catalog.pool())
        .await?;
    row.as_ref().map(job_from_row).transpose()
}

/// Records a queued job for a stored upload, reserving its panorama id, in one transaction.
async fn insert_queued_job(catalog: &Catalog, upload: &Upload<'_>, image_path: &str) -> anyhow::Result<IngestJob> {
    let mut tx = catalog.begin_write().await?;
    let body = async {
        let conn = tx.conn();
        let panorama_id = allocate_panorama_id(conn).await?;
        let meta = &upload.meta;
        let (lat, lon) = meta.position.unzip();
        let row = sqlx::query(&format!(
            "INSERT INTO ingest_jobs (panorama_id, state, external_id, lat, lon, heading_deg, captured_at, \
             image_sha256, image_path) VALUES (?, 'queued', ?, ?, ?, ?, ?, ?, ?) RETURNING {JOB_COLUMNS}"
        ))
        .bind(panorama_id)
        .bind(&meta.external_id)
        .bind(lat)
        .bind(lon)
        .bind(meta.heading_deg)
        .bind(&meta.captured_at)
        .bind(&upload.image_sha256)
        .bind(image_path)
        .fetch_one(conn)
        .await?;
        anyhow::Ok(row)
    }
    .await;
    let row = tx.finish(body).await?;
    job_from_row(&row)
}

/// Why an upload was refused before anything was stored.
#[derive(Debug, thiserror::Error)]
pub enum EnqueueError {
    #[error("external id {0:?} already belongs to panorama {1}")]
    ExternalIdTaken(String, i64),
    #[error(transparent)]
    Other(#[from] anyhow::Error),
}

impl Gallery {
    /// Stores an upload durably and queues it for indexing. Idempotent per image: re-posting an
    /// image that is indexed or queued returns its existing job (and `false`).
    pub async fn enqueue(&self, upload: Upload<'_>) -> Result<(IngestJob, bool), EnqueueError> {
        self.ensure_writable()?;
        if let Some((lat, lon)) = upload.meta.position
            && !((-90.0..=90.0).contains(&lat) && (-180.0..=180.0).contains(&lon))
        {
            return Err(anyhow::anyhow!("lat/lon out of range").into());
        }
        let _guard = self.write_lock.lock().await;
        let pool = self.catalog.pool();
        if let Some(id) = self.catalog.live_by_sha256(&upload.image_sha256).await? {
            if let Some(job) = job_where(&self.catalog, "panorama_id", id).await? {
                return Ok((job, false));
            }
            // Indexed by the CLI: record a finished job so the client still gets a job to poll.
            let row = sqlx::query(&format!(
                "INSERT INTO ingest_jobs (panorama_id, state, external_id, lat, lon, heading_deg, captured_at, \
                 image_sha256, image_path) SELECT id, 'done', external_id, lat, lon, heading_deg, captured_at, \
                 image_sha256, image_path FROM panoramas WHERE id = ? RETURNING {JOB_COLUMNS}"
            ))
            .bind(id)
            .fetch_one(pool)
            .await
            .map_err(anyhow::Error::from)?;
            return Ok((job_from_row(&row)?, false));
        }
        let queued =
            sqlx::query(&format!("SELECT {JOB_COLUMNS} FROM ingest_jobs WHERE image_sha256 = ? AND state = 'queued'"))
                .bind(&upload.image_sha256)
                .fetch_optional(pool)
                .await
                .map_err(anyhow::Error::from)?;
        if let Some(row) = queued {
            return Ok((job_from_row(&row)?, false));
        }
        if let Some(external_id) = &upload.meta.external_id {
            let taken: Option<i64> = sqlx::query_scalar(
                "SELECT id FROM panoramas WHERE external_id = ? AND state = 'ready' \
                 UNION ALL SELECT panorama_id FROM ingest_jobs WHERE external_id = ? AND state = 'queued'",
            )
            .bind(external_id)
            .bind(external_id)
            .fetch_optional(pool)
            .await
            .map_err(anyhow::Error::from)?;
            if let Some(id) = taken {
                return Err(EnqueueError::ExternalIdTaken(external_id.clone(), id));
            }
        }
        // The image first: a crash after this leaves an unnamed file, which the next writer sweeps.
        let image = self.store_image(upload.image_bytes, &upload.image_sha256, upload.image_extension)?;
        let committed = insert_queued_job(&self.catalog, &upload, &image.path).await;
        if committed.is_err() {
            // Not acknowledged, so not kept: its bytes would only fill the disk further.
            self.discard_new_image(&image);
        }
        Ok((committed?, true))
    }

    pub async fn job(&self, id: i64) -> anyhow::Result<Option<IngestJob>> {
        job_where(&self.catalog, "id", id).await
    }

    /// The job that reserved this panorama id, if it came through the API.
    pub async fn job_for_panorama(&self, panorama_id: i64) -> anyhow::Result<Option<IngestJob>> {
        job_where(&self.catalog, "panorama_id", panorama_id).await
    }

    /// Jobs still to index, oldest first.
    pub async fn queued_jobs(&self) -> anyhow::Result<Vec<IngestJob>> {
        let rows = sqlx::query(&format!("SELECT {JOB_COLUMNS} FROM ingest_jobs WHERE state = 'queued' ORDER BY id"))
            .fetch_all(self.catalog.pool())
            .await?;
        rows.iter().map(job_from_row).collect()
    }

    /// Records how a queued job ended. A job no longer queued (cancelled meanwhile) keeps its state,
    /// and the answer is false.
    pub async fn finish_job(&self, id: i64, outcome: Result<(), String>) -> anyhow::Result<bool> {
        let (state, error) = match outcome {
            Ok(()) => ("done", None),
            Err(e) => ("failed", Some(e)),
        };
        let done = sqlx::query(
            "UPDATE ingest_jobs SET state = ?, error = ?, updated_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') \
             WHERE id = ? AND state = 'queued'",
        )
        .bind(state)
        .bind(error)
        .bind(id)
        .execute(self.catalog.pool())
        .await?;
        Ok(done.rows_affected() > 0)
    }

    /// Cancels the queued job that reserved `panorama_id`; false when there is none.
    pub async fn cancel_queued(&self, panorama_id: i64) -> anyhow::Result<bool> {
        self.ensure_writable()?;
        let _guard = self.write_lock.lock().await;
        let done = sqlx::query(
            "UPDATE ingest_jobs SET state = 'cancelled', updated_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') \
             WHERE panorama_id = ? AND state = 'queued'",
        )
        .bind(panorama_id)
        .execute(self.catalog.pool())
        .await?;
        Ok(done.rows_affected() > 0)
    }

    /// Queued jobs: the indexing backlog.
    pub async fn queued_job_count(&self) -> anyhow::Result<i64> {
        Ok(sqlx::query_scalar("SELECT count(*) FROM ingest_jobs WHERE state = 'queued'")
            .fetch_one(self.catalog.pool())
            .await?)
    }
}
