//! Ingest jobs: uploads the admin API has acknowledged, indexed in the background.
//!
//! An upload is acknowledged only after its image is on disk (durably, where the panorama will keep
//! it) and its job row has committed, so a crash never loses an acknowledged upload: on restart every
//! `queued` job is indexed again. The job reserves the panorama's id at upload time, so the id the
//! client got back is the id the panorama will have, and indexing a job twice (a crash between the
//! panorama's commit and the job's) finds the panorama already there.

use serde::Serialize;

use super::Gallery;
use super::catalog::PanoramaMeta;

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
    pub(super) fn parse(s: &str) -> anyhow::Result<Self> {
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

/// Why an upload was refused before anything was stored.
#[derive(Debug, thiserror::Error)]
pub enum EnqueueError {
    #[error("external id {0:?} already belongs to panorama {1}")]
    ExternalIdTaken(String, i64),
    /// The image is queued already under other fields, which this upload would silently lose.
    #[error(
        "this image is already queued as job {} (panorama {}) with other fields; wait for that job, or delete \
         panorama {} and upload it again",
        .0.id, .0.panorama_id, .0.panorama_id
    )]
    QueuedWithOtherFields(Box<IngestJob>),
    #[error(transparent)]
    Other(#[from] anyhow::Error),
}

/// An image re-posted while its job is queued: the same job when the fields match (a retry),
/// refused when they differ. Every store answers so.
pub fn queued_again(job: IngestJob, meta: &PanoramaMeta) -> Result<(IngestJob, bool), EnqueueError> {
    if &job.meta == meta { Ok((job, false)) } else { Err(EnqueueError::QueuedWithOtherFields(Box::new(job))) }
}

/// The add of a panorama whose ingest job was cancelled (the panorama deleted) while it was being
/// indexed: refused in the commit's own transaction, so a panorama the admin was told is deleted
/// never becomes searchable, whenever the process stops.
#[derive(Debug, thiserror::Error)]
#[error("the ingest job of panorama {0} was cancelled (the panorama deleted); it is not stored")]
pub struct JobCancelled(pub i64);

impl Gallery {
    /// Stores an upload durably and queues it for indexing. Idempotent per image: re-posting an
    /// image that is indexed, or queued with the same fields, returns its existing job (and
    /// `false`); queued with other fields, it is refused ([`EnqueueError::QueuedWithOtherFields`]).
    pub async fn enqueue(&self, upload: Upload<'_>) -> Result<(IngestJob, bool), EnqueueError> {
        self.ensure_writable()?;
        if let Some((lat, lon)) = upload.meta.position
            && !((-90.0..=90.0).contains(&lat) && (-180.0..=180.0).contains(&lon))
        {
            return Err(anyhow::anyhow!("lat/lon out of range").into());
        }
        let _guard = self.write_lock.lock().await;
        if let Some(id) = self.catalog.live_by_sha256(&upload.image_sha256).await? {
            if let Some(job) = self.catalog.job_for_panorama(id).await? {
                return Ok((job, false));
            }
            // Indexed by the CLI: record a finished job so the client still gets a job to poll.
            return Ok((self.catalog.record_done_job(id).await?, false));
        }
        if let Some(job) = self.catalog.queued_job_for_image(&upload.image_sha256).await? {
            return queued_again(job, &upload.meta);
        }
        if let Some(external_id) = &upload.meta.external_id
            && let Some(id) = self.catalog.external_id_holder(external_id).await?
        {
            return Err(EnqueueError::ExternalIdTaken(external_id.clone(), id));
        }
        // The image first: a crash after this leaves an unnamed file, which the next writer sweeps.
        let image =
            self.store_image(upload.image_bytes, &upload.image_sha256, upload.image_extension, "upload.image_write")?;
        crate::phase::mark("upload.job_commit");
        let committed = self.catalog.insert_queued_job(&upload.meta, &upload.image_sha256, &image.path).await;
        if committed.is_err() {
            // Not acknowledged, so not kept: its bytes would only fill the disk further.
            self.discard_new_image(&image);
        }
        Ok((committed?, true))
    }

    pub async fn job(&self, id: i64) -> anyhow::Result<Option<IngestJob>> {
        self.catalog.job(id).await
    }

    /// The job that reserved this panorama id, if it came through the API.
    pub async fn job_for_panorama(&self, panorama_id: i64) -> anyhow::Result<Option<IngestJob>> {
        self.catalog.job_for_panorama(panorama_id).await
    }

    /// Jobs still to index, oldest first.
    pub async fn queued_jobs(&self) -> anyhow::Result<Vec<IngestJob>> {
        self.catalog.queued_jobs().await
    }

    /// Records how a queued job ended. A job no longer queued (cancelled meanwhile) keeps its state,
    /// and the answer is false.
    pub async fn finish_job(&self, id: i64, outcome: Result<(), String>) -> anyhow::Result<bool> {
        self.catalog.finish_job(id, outcome).await
    }

    /// Cancels the queued job that reserved `panorama_id`; false when there is none. From then on
    /// the job's panorama cannot commit: its add is refused with [`JobCancelled`].
    pub async fn cancel_queued(&self, panorama_id: i64) -> anyhow::Result<bool> {
        self.ensure_writable()?;
        let _guard = self.write_lock.lock().await;
        self.catalog.cancel_queued(panorama_id).await
    }

    /// Queued jobs: the indexing backlog.
    pub async fn queued_job_count(&self) -> anyhow::Result<i64> {
        self.catalog.queued_job_count().await
    }
}
