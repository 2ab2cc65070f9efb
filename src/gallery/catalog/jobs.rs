//! The ingest queue's SQL (`ingest_jobs`): what `gallery::jobs` asks of the catalog.

use sqlx::Row;

use super::{Catalog, PanoramaMeta, allocate_panorama_id};
use crate::gallery::jobs::{IngestJob, JobState};
use crate::windows::Coverage;

const JOB_COLUMNS: &str = "id, panorama_id, state, external_id, lat, lon, heading_deg, captured_at, image_sha256, \
     image_path, error, created_at, updated_at, h_coverage_deg, v_coverage_deg";

fn job_from_row(row: &sqlx::sqlite::SqliteRow) -> anyhow::Result<IngestJob> {
    let lat: Option<f64> = row.try_get("lat")?;
    let lon: Option<f64> = row.try_get("lon")?;
    let h_coverage: Option<f64> = row.try_get("h_coverage_deg")?;
    let v_coverage: Option<f64> = row.try_get("v_coverage_deg")?;
    Ok(IngestJob {
        id: row.try_get("id")?,
        panorama_id: row.try_get("panorama_id")?,
        state: JobState::parse(row.try_get("state")?)?,
        meta: PanoramaMeta {
            external_id: row.try_get("external_id")?,
            position: lat.zip(lon),
            heading_deg: row.try_get("heading_deg")?,
            captured_at: row.try_get("captured_at")?,
            coverage: h_coverage.zip(v_coverage).map(|(h, v)| Coverage::new(h, v)).transpose()?,
        },
        image_sha256: row.try_get("image_sha256")?,
        image_path: row.try_get("image_path")?,
        error: row.try_get("error")?,
        created_at: row.try_get("created_at")?,
        updated_at: row.try_get("updated_at")?,
    })
}

impl Catalog {
    /// The stored images of queued jobs: not yet named by a panorama, but not garbage either.
    pub(in crate::gallery) async fn queued_images(&self) -> anyhow::Result<Vec<String>> {
        let rows =
            sqlx::query("SELECT image_path FROM ingest_jobs WHERE state = 'queued'").fetch_all(&self.pool).await?;
        Ok(rows.iter().map(|r| r.get(0)).collect())
    }

    async fn job_where(&self, condition: &str, value: i64) -> anyhow::Result<Option<IngestJob>> {
        let row = sqlx::query(&format!("SELECT {JOB_COLUMNS} FROM ingest_jobs WHERE {condition} = ?"))
            .bind(value)
            .fetch_optional(&self.pool)
            .await?;
        row.as_ref().map(job_from_row).transpose()
    }

    pub(in crate::gallery) async fn job(&self, id: i64) -> anyhow::Result<Option<IngestJob>> {
        self.job_where("id", id).await
    }

    pub(in crate::gallery) async fn job_for_panorama(&self, panorama_id: i64) -> anyhow::Result<Option<IngestJob>> {
        self.job_where("panorama_id", panorama_id).await
    }

    /// Records a finished job for a panorama indexed without one (by the CLI).
    pub(in crate::gallery) async fn record_done_job(&self, panorama_id: i64) -> anyhow::Result<IngestJob> {
        let row = sqlx::query(&format!(
            "INSERT INTO ingest_jobs (panorama_id, state, external_id, lat, lon, heading_deg, captured_at, \
             image_sha256, image_path, h_coverage_deg, v_coverage_deg) SELECT id, 'done', external_id, lat, lon, \
             heading_deg, captured_at, image_sha256, image_path, h_coverage_deg, v_coverage_deg FROM panoramas \
             WHERE id = ? RETURNING {JOB_COLUMNS}"
        ))
        .bind(panorama_id)
        .fetch_one(&self.pool)
        .await?;
        job_from_row(&row)
    }

    /// The queued job of an image, if any.
    pub(in crate::gallery) async fn queued_job_for_image(&self, sha256: &str) -> anyhow::Result<Option<IngestJob>> {
        let row =
            sqlx::query(&format!("SELECT {JOB_COLUMNS} FROM ingest_jobs WHERE image_sha256 = ? AND state = 'queued'"))
                .bind(sha256)
                .fetch_optional(&self.pool)
                .await?;
        row.as_ref().map(job_from_row).transpose()
    }

    /// The live or queued panorama that holds this external id, if any.
    pub(in crate::gallery) async fn external_id_holder(&self, external_id: &str) -> anyhow::Result<Option<i64>> {
        Ok(sqlx::query_scalar(
            "SELECT id FROM panoramas WHERE external_id = ? AND state = 'ready' \
             UNION ALL SELECT panorama_id FROM ingest_jobs WHERE external_id = ? AND state = 'queued'",
        )
        .bind(external_id)
        .bind(external_id)
        .fetch_optional(&self.pool)
        .await?)
    }

    /// Records a queued job for a stored upload, reserving its panorama id, in one transaction.
    pub(in crate::gallery) async fn insert_queued_job(
        &self,
        meta: &PanoramaMeta,
        image_sha256: &str,
        image_path: &str,
    ) -> anyhow::Result<IngestJob> {
        let mut tx = self.begin_write().await?;
        let body = async {
            let conn = tx.conn();
            let panorama_id = allocate_panorama_id(conn).await?;
            let (lat, lon) = meta.position.unzip();
            let row = sqlx::query(&format!(
                "INSERT INTO ingest_jobs (panorama_id, state, external_id, lat, lon, heading_deg, captured_at, \
                 image_sha256, image_path, h_coverage_deg, v_coverage_deg) \
                 VALUES (?, 'queued', ?, ?, ?, ?, ?, ?, ?, ?, ?) RETURNING {JOB_COLUMNS}"
            ))
            .bind(panorama_id)
            .bind(&meta.external_id)
            .bind(lat)
            .bind(lon)
            .bind(meta.heading_deg)
            .bind(&meta.captured_at)
            .bind(image_sha256)
            .bind(image_path)
            .bind(meta.coverage.map(|c| c.horizontal_deg))
            .bind(meta.coverage.map(|c| c.vertical_deg))
            .fetch_one(conn)
            .await?;
            anyhow::Ok(row)
        }
        .await;
        let row = tx.finish(body).await?;
        job_from_row(&row)
    }

    /// Jobs still to index, oldest first.
    pub(in crate::gallery) async fn queued_jobs(&self) -> anyhow::Result<Vec<IngestJob>> {
        let rows = sqlx::query(&format!("SELECT {JOB_COLUMNS} FROM ingest_jobs WHERE state = 'queued' ORDER BY id"))
            .fetch_all(&self.pool)
            .await?;
        rows.iter().map(job_from_row).collect()
    }

    /// Records how a queued job ended; false when it is no longer queued.
    pub(in crate::gallery) async fn finish_job(&self, id: i64, outcome: Result<(), String>) -> anyhow::Result<bool> {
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
        .execute(&self.pool)
        .await?;
        Ok(done.rows_affected() > 0)
    }

    /// Cancels the queued job that reserved `panorama_id`; false when there is none.
    pub(in crate::gallery) async fn cancel_queued(&self, panorama_id: i64) -> anyhow::Result<bool> {
        let done = sqlx::query(
            "UPDATE ingest_jobs SET state = 'cancelled', updated_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') \
             WHERE panorama_id = ? AND state = 'queued'",
        )
        .bind(panorama_id)
        .execute(&self.pool)
        .await?;
        Ok(done.rows_affected() > 0)
    }

    pub(in crate::gallery) async fn queued_job_count(&self) -> anyhow::Result<i64> {
        Ok(sqlx::query_scalar("SELECT count(*) FROM ingest_jobs WHERE state = 'queued'").fetch_one(&self.pool).await?)
    }
}
