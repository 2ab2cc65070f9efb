//! The background ingest worker: indexes queued uploads one at a time, oldest first.
//!
//! It reads each job's stored image, decodes, renders and encodes its windows on a blocking thread,
//! and adds the panorama under the id the job reserved. A job cancelled (deleted) while it was being
//! indexed is deleted again right after. Failures are recorded on the job; they never stop the
//! worker. A full disk is not a failure of the job: it stays queued, and the worker waits (with a
//! growing pause, never a busy loop) until a write succeeds again. On shutdown it finishes the
//! current job; the rest stay queued for the next start.

use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;

use super::Service;
use crate::encoder::preprocess;
use crate::gallery::{AddOutcome, IndexedPanorama, IngestJob, is_disk_full};
use crate::indexer;

/// The first pause after a full disk; it doubles up to [`MAX_FULL_DISK_PAUSE`].
const FULL_DISK_PAUSE: Duration = Duration::from_millis(250);
/// Short, so indexing resumes within seconds of space coming back.
const MAX_FULL_DISK_PAUSE: Duration = Duration::from_secs(4);

pub async fn run_worker(service: Arc<Service>, max_pixels: u64, mut stop: tokio::sync::watch::Receiver<bool>) {
    let mut pause = FULL_DISK_PAUSE;
    let mut retained = None;
    loop {
        if *stop.borrow() {
            return;
        }
        let jobs = match service.gallery.queued_jobs().await {
            Ok(jobs) => jobs,
            Err(err) => {
                tracing::error!(error = %format!("{err:#}"), "reading the ingest queue");
                tokio::time::sleep(Duration::from_secs(1)).await;
                continue;
            }
        };
        if jobs.is_empty() {
            crate::phase::mark("ingest.idle");
            service.ingest_wakeup.notified().await;
            continue;
        }
        for job in jobs {
            if *stop.borrow() {
                return;
            }
            let id = job.id;
            match index_job(&service, job, max_pixels, &mut retained).await {
                Ok(()) => pause = FULL_DISK_PAUSE,
                Err(JobError::DiskFull(err)) => {
                    tracing::warn!(job = id, error = %format!("{err:#}"), pause_ms = pause.as_millis() as u64,
                        "disk full; the job stays queued");
                    tokio::select! {
                        _ = tokio::time::sleep(pause) => {}
                        _ = stop.changed() => {}
                    }
                    pause = (pause * 2).min(MAX_FULL_DISK_PAUSE);
                    // Re-read the queue: the job may have been cancelled meanwhile.
                    break;
                }
                Err(JobError::Failed(err)) => {
                    pause = FULL_DISK_PAUSE;
                    tracing::warn!(job = id, error = %format!("{err:#}"), "ingest failed");
                }
            }
            let _ = service.job_finished.send(id);
        }
    }
}

/// How indexing a job went wrong.
enum JobError {
    /// Nothing was recorded; the job stays queued and is retried.
    DiskFull(anyhow::Error),
    /// Recorded on the job (or, if recording failed too, the job stays queued).
    Failed(anyhow::Error),
}

impl From<anyhow::Error> for JobError {
    fn from(err: anyhow::Error) -> Self {
        if is_disk_full(&err) { Self::DiskFull(err) } else { Self::Failed(err) }
    }
}

async fn index_job(
    service: &Service,
    job: IngestJob,
    max_pixels: u64,
    retained: &mut Option<EncodedJob>,
) -> Result<(), JobError> {
    let result = add_job(service, &job, max_pixels, retained).await;
    if let Err(err) = result {
        if is_disk_full(&err) {
            return Err(JobError::DiskFull(err));
        }
        service.gallery.finish_job(job.id, Err(format!("{err:#}"))).await?;
        return Err(JobError::Failed(err));
    }
    // A retry after a crash or a full disk finds the panorama already added under its id, so a
    // failure to record `done` here is healed by the next attempt.
    crate::phase::mark("ingest.job_done");
    if !service.gallery.finish_job(job.id, Ok(())).await? {
        // Cancelled while it was being indexed: the delete wins.
        service.gallery.delete(job.panorama_id).await?;
    }
    Ok(())
}

/// A job's panorama, decoded, cut into windows and encoded: what a retry after a full disk reuses.
struct EncodedJob {
    job_id: i64,
    bytes: Vec<u8>,
    extension: String,
    width: u32,
    height: u32,
    plan: Vec<crate::windows::Window>,
    descriptors: Vec<Vec<f32>>,
    /// The sidecar's local-features file, written before the add (see `rerank::store`).
    local_features: Option<Vec<u8>>,
}

/// Encodes the job (or takes what an attempt that met a full disk kept) and adds the panorama. On a
/// full disk the encoding is kept in `retained`, so waiting for space costs no encoder time.
async fn add_job(
    service: &Service,
    job: &IngestJob,
    max_pixels: u64,
    retained: &mut Option<EncodedJob>,
) -> anyhow::Result<AddOutcome> {
    let encoded = match retained.take() {
        Some(encoded) if encoded.job_id == job.id => encoded,
        _ => {
            crate::phase::mark("ingest.encode");
            encode_job(service, job, max_pixels).await?
        }
    };
    let outcome = match (&encoded.local_features, &service.local_features) {
        // A retry after a full disk may find the file stored already (it is named by the image).
        (Some(bytes), Some(store)) if !store.contains(&job.image_sha256) => {
            let (store, bytes, sha256) = (store.clone(), bytes.clone(), job.image_sha256.clone());
            tokio::task::spawn_blocking(move || store.write_file(&sha256, &bytes))
                .await
                .context("the local-features writer panicked")?
        }
        _ => Ok(()),
    };
    let outcome = match outcome {
        Ok(()) => {
            service
                .gallery
                .add(IndexedPanorama {
                    meta: job.meta.clone(),
                    width: encoded.width,
                    height: encoded.height,
                    image_bytes: &encoded.bytes,
                    image_extension: &encoded.extension,
                    image_sha256: job.image_sha256.clone(),
                    windows: &encoded.plan,
                    descriptors: &encoded.descriptors,
                    reserved_id: Some(job.panorama_id),
                })
                .await
        }
        Err(err) => Err(err),
    };
    let outcome = match outcome {
        Err(err) if is_disk_full(&err) => {
            *retained = Some(encoded);
            return Err(err);
        }
        other => other?,
    };
    anyhow::ensure!(
        outcome.panorama_id() == job.panorama_id,
        "the image is already panorama {}, not {}",
        outcome.panorama_id(),
        job.panorama_id
    );
    Ok(outcome)
}

async fn encode_job(service: &Service, job: &IngestJob, max_pixels: u64) -> anyhow::Result<EncodedJob> {
    let path = service.gallery.dir().join(&job.image_path);
    let bytes = tokio::fs::read(&path).await.with_context(|| format!("reading {}", path.display()))?;
    let encoder = Arc::clone(&service.encoder);
    let windows = service.gallery.config().windows;
    let shared_map = service.shared_map;
    let coverage = job.meta.coverage;
    // A gallery that stores local features (for re-ranking) gets them for uploads too.
    let local = service.local_features.clone();
    let (bytes, width, height, encoded) = tokio::task::spawn_blocking(move || {
        let panorama = preprocess::decode_image(&bytes, max_pixels)?;
        let encoded = indexer::encode_panorama(&encoder, &windows, &panorama, coverage, shared_map, local.as_ref())?;
        anyhow::Ok((bytes, panorama.width(), panorama.height(), encoded))
    })
    .await
    .context("the indexing thread panicked")??;
    let extension = path.extension().and_then(|e| e.to_str()).unwrap_or("jpg").to_string();
    Ok(EncodedJob {
        job_id: job.id,
        bytes,
        extension,
        width,
        height,
        plan: encoded.windows,
        descriptors: encoded.descriptors,
        local_features: encoded.local_features,
    })
}
