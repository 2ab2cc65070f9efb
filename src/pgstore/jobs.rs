//! The ingest queue in Postgres: the embedded store's rules (an upload stored and its job
//! committed in one transaction, the panorama id reserved, idempotent per image sha256), shared by
//! every node. Enqueues are serialised by a transaction-scoped advisory lock, as the embedded
//! store serialises them by its write lock; jobs are taken with `FOR UPDATE SKIP LOCKED`.

use std::time::Duration;

use anyhow::bail;
use sqlx::postgres::{PgPool, PgRow};
use sqlx::{Postgres, Row, Transaction};

use crate::gallery::{EnqueueError, IngestJob, JobState, PanoramaMeta, Upload};

/// The advisory lock key of enqueues ("panoloc" in ASCII).
const ENQUEUE_LOCK: i64 = 0x70616e6f6c6f63;
const JOB_COLUMNS: &str = "j.id, j.panorama_id, j.state, j.external_id, j.lat, j.lon, j.heading_deg, j.captured_at, \
     j.h_coverage_deg, j.v_coverage_deg, j.image_sha256, COALESCE(i.extension, 'jpg') AS extension, j.error, \
     j.created_at, j.updated_at";
const NOW: &str = "to_char(now() AT TIME ZONE 'UTC', 'YYYY-MM-DD\"T\"HH24:MI:SS.MS\"Z\"')";

fn job_from_row(row: &PgRow) -> anyhow::Result<IngestJob> {
    let state = match row.try_get::<String, _>("state")?.as_str() {
        "queued" => JobState::Queued,
        "done" => JobState::Done,
        "failed" => JobState::Failed,
        "cancelled" => JobState::Cancelled,
        other => bail!("unknown job state {other:?}"),
    };
    let lat: Option<f64> = row.try_get("lat")?;
    let lon: Option<f64> = row.try_get("lon")?;
    let coverage = match (row.try_get::<Option<f64>, _>("h_coverage_deg")?, row.try_get("v_coverage_deg")?) {
        (Some(h), Some(v)) => Some(crate::windows::Coverage::new(h, v)?),
        _ => None,
    };
    let sha256: String = row.try_get("image_sha256")?;
    let extension: String = row.try_get("extension")?;
    Ok(IngestJob {
        id: row.try_get("id")?,
        panorama_id: row.try_get("panorama_id")?,
        state,
        meta: PanoramaMeta {
            external_id: row.try_get("external_id")?,
            position: lat.zip(lon),
            heading_deg: row.try_get("heading_deg")?,
            captured_at: row.try_get("captured_at")?,
            coverage,
        },
        image_path: super::image_path(&sha256, &extension),
        image_sha256: sha256,
        error: row.try_get("error")?,
        created_at: row.try_get("created_at")?,
        updated_at: row.try_get("updated_at")?,
    })
}

async fn job_where<T>(tx: &mut Transaction<'_, Postgres>, clause: &str, value: T) -> anyhow::Result<Option<IngestJob>>
where
    T: for<'q> sqlx::Encode<'q, Postgres> + sqlx::Type<Postgres> + Send,
{
    let row = sqlx::query(&format!(
        "SELECT {JOB_COLUMNS} FROM ingest_jobs j LEFT JOIN images i ON i.sha256 = j.image_sha256 WHERE {clause} \
         ORDER BY j.id LIMIT 1"
    ))
    .bind(value)
    .fetch_optional(&mut **tx)
    .await?;
    row.as_ref().map(job_from_row).transpose()
}

pub(super) async fn job(pool: &PgPool, clause: &str, id: i64) -> anyhow::Result<Option<IngestJob>> {
    let row = sqlx::query(&format!(
        "SELECT {JOB_COLUMNS} FROM ingest_jobs j LEFT JOIN images i ON i.sha256 = j.image_sha256 WHERE {clause}"
    ))
    .bind(id)
    .fetch_optional(pool)
    .await?;
    row.as_ref().map(job_from_row).transpose()
}

pub(super) async fn queued(pool: &PgPool) -> anyhow::Result<Vec<IngestJob>> {
    let rows = sqlx::query(&format!(
        "SELECT {JOB_COLUMNS} FROM ingest_jobs j LEFT JOIN images i ON i.sha256 = j.image_sha256 \
         WHERE j.state = 'queued' ORDER BY j.id"
    ))
    .fetch_all(pool)
    .await?;
    rows.iter().map(job_from_row).collect()
}

pub(super) async fn enqueue(pool: &PgPool, upload: Upload<'_>) -> Result<(IngestJob, bool), EnqueueError> {
    if let Some((lat, lon)) = upload.meta.position
        && !((-90.0..=90.0).contains(&lat) && (-180.0..=180.0).contains(&lon))
    {
        return Err(anyhow::anyhow!("lat/lon out of range").into());
    }
    let mut tx = pool.begin().await.map_err(anyhow::Error::from)?;
    sqlx::query("SELECT pg_advisory_xact_lock($1)")
        .bind(ENQUEUE_LOCK)
        .execute(&mut *tx)
        .await
        .map_err(anyhow::Error::from)?;
    let sha = upload.image_sha256.as_str();
    let live: Option<i64> = sqlx::query_scalar("SELECT id FROM panoramas WHERE image_sha256 = $1 AND state = 'ready'")
        .bind(sha)
        .fetch_optional(&mut *tx)
        .await
        .map_err(anyhow::Error::from)?;
    if let Some(id) = live {
        if let Some(job) = job_where(&mut tx, "j.panorama_id = $1", id).await? {
            return Ok((job, false));
        }
        // Indexed by the CLI: record a finished job so the client still gets a job to poll.
        sqlx::query(
            "INSERT INTO ingest_jobs (panorama_id, state, external_id, lat, lon, heading_deg, captured_at, \
             image_sha256, h_coverage_deg, v_coverage_deg) SELECT id, 'done', external_id, lat, lon, heading_deg, \
             captured_at, image_sha256, h_coverage_deg, v_coverage_deg FROM panoramas WHERE id = $1",
        )
        .bind(id)
        .execute(&mut *tx)
        .await
        .map_err(anyhow::Error::from)?;
        let job = job_where(&mut tx, "j.panorama_id = $1", id).await?.expect("just recorded");
        tx.commit().await.map_err(anyhow::Error::from)?;
        return Ok((job, false));
    }
    if let Some(job) = job_where(&mut tx, "j.image_sha256 = $1 AND j.state = 'queued'", sha).await? {
        return crate::gallery::queued_again(job, &upload.meta);
    }
    if let Some(external_id) = &upload.meta.external_id {
        let holder: Option<i64> = sqlx::query_scalar(
            "SELECT id FROM panoramas WHERE external_id = $1 AND state = 'ready' \
             UNION ALL SELECT panorama_id FROM ingest_jobs WHERE external_id = $1 AND state = 'queued' LIMIT 1",
        )
        .bind(external_id)
        .fetch_optional(&mut *tx)
        .await
        .map_err(anyhow::Error::from)?;
        if let Some(id) = holder {
            return Err(EnqueueError::ExternalIdTaken(external_id.clone(), id));
        }
    }
    crate::phase::mark("upload.image_write");
    super::store_image(&mut tx, sha, upload.image_extension, upload.image_bytes).await?;
    let (lat, lon) = upload.meta.position.unzip();
    let id: i64 = sqlx::query_scalar(
        "INSERT INTO ingest_jobs (panorama_id, state, external_id, lat, lon, heading_deg, captured_at, image_sha256, \
         h_coverage_deg, v_coverage_deg) VALUES (nextval('panorama_ids'), 'queued', $1, $2, $3, $4, $5, $6, $7, $8) \
         RETURNING id",
    )
    .bind(&upload.meta.external_id)
    .bind(lat)
    .bind(lon)
    .bind(upload.meta.heading_deg)
    .bind(&upload.meta.captured_at)
    .bind(sha)
    .bind(upload.meta.coverage.map(|c| c.horizontal_deg))
    .bind(upload.meta.coverage.map(|c| c.vertical_deg))
    .fetch_one(&mut *tx)
    .await
    .map_err(anyhow::Error::from)?;
    let job = job_where(&mut tx, "j.id = $1", id).await?.expect("just inserted");
    crate::phase::mark("upload.job_commit");
    tx.commit().await.map_err(anyhow::Error::from)?;
    Ok((job, true))
}

/// The oldest queued job no other node holds, leased to this one for `lease`: taken with
/// `FOR UPDATE SKIP LOCKED`, so nodes asking at once get different jobs.
pub(super) async fn claim(pool: &PgPool, lease: Duration) -> anyhow::Result<Option<IngestJob>> {
    let mut tx = pool.begin().await?;
    let id: Option<i64> = sqlx::query_scalar(
        "SELECT id FROM ingest_jobs WHERE state = 'queued' AND (leased_until IS NULL OR leased_until < now()) \
         ORDER BY id LIMIT 1 FOR UPDATE SKIP LOCKED",
    )
    .fetch_optional(&mut *tx)
    .await?;
    let Some(id) = id else { return Ok(None) };
    sqlx::query("UPDATE ingest_jobs SET leased_until = now() + make_interval(secs => $2) WHERE id = $1")
        .bind(id)
        .bind(lease.as_secs_f64())
        .execute(&mut *tx)
        .await?;
    let job = job_where(&mut tx, "j.id = $1", id).await?;
    tx.commit().await?;
    Ok(job)
}

/// Moves a queued job's lease to `lease` from now. It does not ask who holds it: a node that
/// renews a job another node took over (after its own lease lapsed) only delays a take-over, and
/// the two indexings end in one panorama (the id is reserved; the second add is a duplicate).
pub(super) async fn renew(pool: &PgPool, id: i64, lease: Duration) -> anyhow::Result<bool> {
    let renewed = sqlx::query(
        "UPDATE ingest_jobs SET leased_until = now() + make_interval(secs => $2) WHERE id = $1 AND state = 'queued'",
    )
    .bind(id)
    .bind(lease.as_secs_f64())
    .execute(pool)
    .await?;
    Ok(renewed.rows_affected() == 1)
}

pub(super) async fn finish(pool: &PgPool, id: i64, outcome: Result<(), String>) -> anyhow::Result<bool> {
    let (state, error) = match outcome {
        Ok(()) => ("done", None),
        Err(e) => ("failed", Some(e)),
    };
    let done = sqlx::query(&format!(
        "UPDATE ingest_jobs SET state = $2, error = $3, leased_until = NULL, updated_at = {NOW} \
         WHERE id = $1 AND state = 'queued'"
    ))
    .bind(id)
    .bind(state)
    .bind(error)
    .execute(pool)
    .await?;
    Ok(done.rows_affected() == 1)
}

pub(super) async fn cancel_queued(pool: &PgPool, panorama_id: i64) -> anyhow::Result<bool> {
    let done = sqlx::query(&format!(
        "UPDATE ingest_jobs SET state = 'cancelled', leased_until = NULL, updated_at = {NOW} \
         WHERE panorama_id = $1 AND state = 'queued'"
    ))
    .bind(panorama_id)
    .execute(pool)
    .await?;
    Ok(done.rows_affected() == 1)
}
