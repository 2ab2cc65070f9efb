//! The background ingest worker: indexes queued uploads one at a time, oldest first.
//!
//! It claims each job from the store (`Store::claim_job`, under a lease, so nodes that share a
//! database never index the same job at once), reads its stored image through the store, decodes,
//! renders and encodes its windows on a blocking thread, and adds the panorama under the id the job
//! reserved. A job cancelled (deleted) while it was being indexed is refused by the store at its
//! commit (or, cancelled just after it, tombstoned by the delete and again here).
//! Failures are recorded on the job; they never stop the worker. A full disk, or a database out of
//! reach, is not a failure of the job: this worker keeps it and retries it (with a growing pause,
//! never a busy loop) until a write succeeds again. On shutdown it finishes the current job; the
//! rest stay queued for the next start (or another node).

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use anyhow::Context;

use super::Service;
use crate::encoder::preprocess;
use crate::gallery::{AddOutcome, IndexedPanorama, IngestJob, JobCancelled, JobState, Store, is_disk_full};
use crate::indexer;
use crate::pgstore::is_unavailable;

/// The first pause after a full disk; it doubles up to [`MAX_FULL_DISK_PAUSE`].
const FULL_DISK_PAUSE: Duration = Duration::from_millis(250);
/// Short, so indexing resumes within seconds of space coming back.
const MAX_FULL_DISK_PAUSE: Duration = Duration::from_secs(4);
/// How long a claimed job is held against other nodes by default (`serve --job-lease-s`): the
/// worker renews it while it indexes (every third of it), so it only bounds how long a dead node's
/// job waits before another node takes it (a crashed node restarted is another node: it waits too),
/// and how long a live node may go without reaching the database before its job may be indexed
/// twice (harmlessly: see `Store::renew_job`). 30 s: a crash delays its jobs half a minute, and a
/// renewal may be late by 20 s before the job is at risk of a second indexing.
pub const JOB_LEASE: Duration = Duration::from_secs(30);
/// How often an idle worker over a shared store looks for jobs other nodes queued (or left behind
/// when they died); its own node's uploads wake it at once.
const SHARED_POLL: Duration = Duration::from_secs(2);

pub async fn run_worker(
    service: Arc<Service>,
    max_pixels: u64,
    lease: Duration,
    mut stop: tokio::sync::watch::Receiver<bool>,
) {
    let mut pause = FULL_DISK_PAUSE;
    let mut retained = None;
    // A job this worker holds (claimed, its lease ours) and retries after a transient failure.
    let mut held: Option<IngestJob> = None;
    loop {
        if *stop.borrow() {
            return;
        }
        let claimed = match held.take() {
            // Held again, and re-read: it may have been cancelled (or, over a shared store whose
            // lease lapsed while the database was away, finished by another node) meanwhile.
            Some(job) => match renew_and_read(&service, job.id, lease).await {
                Ok(current) => current,
                Err(err) => {
                    tracing::warn!(job = job.id, error = %format!("{err:#}"), "re-reading a held job");
                    held = Some(job);
                    pause_for(&mut stop, Duration::from_secs(1)).await;
                    continue;
                }
            },
            None => match service.store.claim_job(lease).await {
                Ok(Some(job)) => Some(job),
                Ok(None) => {
                    crate::phase::mark("ingest.idle");
                    if service.store.is_shared() {
                        tokio::select! {
                            _ = service.ingest_wakeup.notified() => {}
                            _ = tokio::time::sleep(SHARED_POLL) => {}
                            _ = stop.changed() => {}
                        }
                    } else {
                        service.ingest_wakeup.notified().await;
                    }
                    continue;
                }
                Err(err) => {
                    tracing::error!(error = %format!("{err:#}"), "reading the ingest queue");
                    pause_for(&mut stop, Duration::from_secs(1)).await;
                    continue;
                }
            },
        };
        let Some(job) = claimed else { continue };
        let id = job.id;
        let keeper = LeaseKeeper::start(&service, id, lease);
        let indexed = index_job(&service, job.clone(), max_pixels, &mut retained).await;
        drop(keeper);
        match indexed {
            Ok(()) => {
                pause = FULL_DISK_PAUSE;
                service.disk_full.store(false, Ordering::Relaxed);
            }
            Err(JobError::Transient(err)) => {
                service.disk_full.store(is_disk_full(&err), Ordering::Relaxed);
                tracing::warn!(job = id, error = %format!("{err:#}"), pause_ms = pause.as_millis() as u64,
                    "disk full or store unavailable; the job stays queued");
                held = Some(job);
                pause_for(&mut stop, pause).await;
                pause = (pause * 2).min(MAX_FULL_DISK_PAUSE);
            }
            Err(JobError::Failed(err)) => {
                pause = FULL_DISK_PAUSE;
                tracing::warn!(job = id, error = %format!("{err:#}"), "ingest failed");
            }
        }
        let _ = service.job_finished.send(id);
    }
}

/// A held job's lease renewed, then the job as it is now; None when it is no longer queued.
async fn renew_and_read(service: &Service, id: i64, lease: Duration) -> anyhow::Result<Option<IngestJob>> {
    if !service.store.renew_job(id, lease).await? {
        return Ok(None);
    }
    Ok(service.store.job(id).await?.filter(|j| j.state == JobState::Queued))
}

/// Renews a claimed job's lease every third of it while the job is indexed, so a job slower than
/// its lease (a large panorama, a busy host) stays with the node indexing it; stops when dropped.
/// A renewal that fails (the database away) is retried at the next tick: the job is only taken by
/// another node if this one cannot reach the database for a whole lease.
struct LeaseKeeper(tokio::task::JoinHandle<()>);

impl LeaseKeeper {
    fn start(service: &Arc<Service>, id: i64, lease: Duration) -> Self {
        let service = Arc::clone(service);
        Self(tokio::spawn(async move {
            let every = lease / 3;
            loop {
                tokio::time::sleep(every).await;
                match service.store.renew_job(id, lease).await {
                    Ok(true) => tracing::debug!(job = id, lease_s = lease.as_secs_f64(), "lease renewed"),
                    // Cancelled, or finished by another node: the worker learns which when it finishes.
                    Ok(false) => return,
                    Err(err) => tracing::warn!(job = id, error = %format!("{err:#}"), "renewing the job's lease"),
                }
            }
        }))
    }
}

impl Drop for LeaseKeeper {
    fn drop(&mut self) {
        self.0.abort();
    }
}

/// Sleeps `pause`, or less when the server stops.
async fn pause_for(stop: &mut tokio::sync::watch::Receiver<bool>, pause: Duration) {
    tokio::select! {
        _ = tokio::time::sleep(pause) => {}
        _ = stop.changed() => {}
    }
}

/// How indexing a job went wrong.
enum JobError {
    /// A full disk or a database out of reach: nothing was recorded; the job stays queued and this
    /// worker retries it.
    Transient(anyhow::Error),
    /// Recorded on the job (or, if recording failed too, the job stays queued).
    Failed(anyhow::Error),
}

fn is_transient(err: &anyhow::Error) -> bool {
    is_disk_full(err) || is_unavailable(err)
}

impl From<anyhow::Error> for JobError {
    fn from(err: anyhow::Error) -> Self {
        if is_transient(&err) { Self::Transient(err) } else { Self::Failed(err) }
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
        if is_transient(&err) {
            return Err(JobError::Transient(err));
        }
        if err.chain().any(|cause| cause.is::<JobCancelled>()) {
            // Deleted while it was indexed: the store refused the commit; the job stays cancelled.
            tracing::info!(job = job.id, panorama = job.panorama_id, "deleted while indexed; not stored");
            return Ok(());
        }
        service.store.finish_job(job.id, Err(format!("{err:#}"))).await?;
        return Err(JobError::Failed(err));
    }
    // A retry after a crash or a full disk finds the panorama already added under its id, so a
    // failure to record `done` here is healed by the next attempt.
    crate::phase::mark("ingest.job_done");
    if !service.store.finish_job(job.id, Ok(())).await? {
        // No longer queued: cancelled while it was being indexed (the delete wins), or, over a
        // shared store, finished by another node that took the job after its lease lapsed: the
        // panorama it added is this one (the id is the job's), so it stays.
        let state = service.store.job(job.id).await?.map(|j| j.state);
        if matches!(state, Some(JobState::Cancelled) | None) {
            service.store.delete(job.panorama_id).await?;
        }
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
    /// The local-features blob, added with the panorama.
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
    let outcome = service
        .store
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
            local_features: encoded.local_features.as_deref(),
        })
        .await;
    let outcome = match outcome {
        Err(err) if is_transient(&err) => {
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
    // Through the store: over a shared database the upload may have come in on another node.
    let bytes = service.store.read_image(&job.image_path, &job.image_sha256).await?;
    let encoder = Arc::clone(&service.encoder);
    let windows = service.store.config().windows;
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
    let extension =
        std::path::Path::new(&job.image_path).extension().and_then(|e| e.to_str()).unwrap_or("jpg").to_string();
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
