//! The store's interface: what search, localize and eval read, and what the indexer, the ingest
//! worker and the API write, whichever store holds the gallery.
//!
//! The embedded store ([`super::Gallery`]: SQLite catalog, mmapped segments, HNSW graphs, a head)
//! is the first implementation; the networked one ([`crate::pgstore::PgStore`], PostgreSQL +
//! pgvector) is the second. So the read side is batched (one call for every segment's candidates,
//! one for the window scores of every candidate panorama), and those two calls, the ones that go
//! to storage, are fallible; they stay synchronous because search runs on the encode pool and on
//! rayon, never on the async runtime (the Postgres view waits without blocking a runtime worker).
//! The write side is async. Readers hold an immutable view that writers replace atomically, so the read
//! path takes no lock.

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;

use super::Gallery;
use super::compact::CompactReport;
use super::jobs::{EnqueueError, IngestJob, JobState, Upload};
use super::local::LocalLayout;
use super::snapshot::{GalleryConfig, PanoramaRecord, Snapshot};
use super::verify::GalleryStats;
use super::write::{AddOutcome, IndexedPanorama};
use crate::windows::Window;

/// One part of the gallery's window descriptors that a search asks: a sealed segment with its
/// graph, or the head of windows not sealed yet. Search treats both alike.
pub trait SegmentView: Send + Sync {
    /// Adds to `out` the panoramas owning the `k` windows most similar to `query` (every window's
    /// panorama when there is no graph to ask). Tombstoned panoramas may be among them.
    fn candidates(&self, query: &[f32], k: usize, ef: usize, out: &mut Vec<i64>);

    /// The similarity of each of the panorama's windows to `query`, in window order; None when its
    /// windows are not in this segment.
    fn window_scores(&self, panorama: &PanoramaRecord, query: &[f32]) -> Option<Vec<f32>>;
}

/// A bounding box in WGS84 degrees, edges included.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BBox {
    pub min_lat: f64,
    pub min_lon: f64,
    pub max_lat: f64,
    pub max_lon: f64,
}

impl BBox {
    pub fn contains(&self, (lat, lon): (f64, f64)) -> bool {
        (self.min_lat..=self.max_lat).contains(&lat) && (self.min_lon..=self.max_lon).contains(&lon)
    }
}

/// The windows' local features (re-ranking's input, `gallery::local`), as a view reads them.
pub trait LocalFeatureView {
    /// What the stored features are; None when the gallery keeps none (then search does not re-rank).
    fn local_layout(&self) -> Option<&LocalLayout>;

    /// The values of each (panorama, window index) asked, in that order; None where none are
    /// stored. One round trip for all of them in a networked store.
    fn local_windows(&self, wanted: &[(&PanoramaRecord, u32)]) -> anyhow::Result<Vec<Option<Vec<i8>>>>;

    /// A panorama's whole blob (what `gallery migrate` copies); None when none is stored.
    fn local_blob(&self, panorama: &PanoramaRecord) -> anyhow::Result<Option<Vec<u8>>>;
}

impl<T: LocalFeatureView + ?Sized> LocalFeatureView for Arc<T> {
    fn local_layout(&self) -> Option<&LocalLayout> {
        (**self).local_layout()
    }
    fn local_windows(&self, wanted: &[(&PanoramaRecord, u32)]) -> anyhow::Result<Vec<Option<Vec<i8>>>> {
        (**self).local_windows(wanted)
    }
    fn local_blob(&self, panorama: &PanoramaRecord) -> anyhow::Result<Option<Vec<u8>>> {
        (**self).local_blob(panorama)
    }
}

/// The read side: one consistent view of the gallery, held for the whole of one search.
pub trait StoreView: LocalFeatureView + Send + Sync {
    /// How the gallery was built.
    fn config(&self) -> &GalleryConfig;

    /// The descriptor length, once anything is stored.
    fn dim(&self) -> Option<usize>;

    /// A live panorama's metadata.
    fn panorama(&self, id: i64) -> Option<&Arc<PanoramaRecord>>;

    /// Live panoramas by id.
    fn panoramas(&self) -> Box<dyn Iterator<Item = &Arc<PanoramaRecord>> + '_>;

    fn panorama_count(&self) -> usize;

    /// Windows of live panoramas, sealed and in the head.
    fn live_window_count(&self) -> usize;

    /// Live panoramas with a position inside `bbox` (all of them when None), by id, at most `limit`.
    fn panoramas_in(&self, bbox: Option<BBox>, limit: usize) -> Vec<&Arc<PanoramaRecord>>;

    /// Live panoramas within `radius_m` (haversine) of `center`, by id: a GPS prior's candidates,
    /// read through a spatial index, not a scan of every panorama.
    fn panoramas_near(&self, center: (f64, f64), radius_m: f64) -> Vec<&Arc<PanoramaRecord>>;

    /// The candidate panoramas for `query`: the live owners of each segment's `k` nearest windows
    /// (HNSW breadth `ef`), and of every window in the head, by id.
    /// An error when the store could not be read (a networked store's round trip failed).
    fn candidates(&self, query: &[f32], k: usize, ef: usize) -> anyhow::Result<Vec<&Arc<PanoramaRecord>>>;

    /// The similarity of every window of each panorama to `query` (in window order), in the order
    /// given; empty for a panorama whose windows are gone. An error when the store could not be read.
    fn window_scores(&self, panoramas: &[&Arc<PanoramaRecord>], query: &[f32]) -> anyhow::Result<Vec<Vec<f32>>>;

    /// Every window's stored descriptor (as search reads it, f16 widened to f32), in window order,
    /// for each panorama in the order given: what `gallery migrate` copies into another store. An
    /// error when a panorama's windows are gone (deleted since this view) or unreadable.
    fn window_descriptors(&self, panoramas: &[&Arc<PanoramaRecord>]) -> anyhow::Result<Vec<Vec<Vec<f32>>>>;

    /// The planned windows of a panorama (the gallery's window plan at its size), in row order.
    fn windows_of(&self, panorama: &PanoramaRecord) -> anyhow::Result<Vec<Window>> {
        self.config().windows.plan_covering(panorama.width, panorama.height, panorama.coverage)
    }

    /// Whether a panorama's windows go round in a circle: its last window neighbours its first.
    fn windows_wrap(&self, panorama: &PanoramaRecord) -> bool {
        self.config().windows.cyclic && panorama.coverage.is_none_or(|c| c.wraps())
    }
}

impl<T: StoreView + ?Sized> StoreView for Arc<T> {
    fn config(&self) -> &GalleryConfig {
        (**self).config()
    }
    fn dim(&self) -> Option<usize> {
        (**self).dim()
    }
    fn panorama(&self, id: i64) -> Option<&Arc<PanoramaRecord>> {
        (**self).panorama(id)
    }
    fn panoramas(&self) -> Box<dyn Iterator<Item = &Arc<PanoramaRecord>> + '_> {
        (**self).panoramas()
    }
    fn panorama_count(&self) -> usize {
        (**self).panorama_count()
    }
    fn live_window_count(&self) -> usize {
        (**self).live_window_count()
    }
    fn panoramas_in(&self, bbox: Option<BBox>, limit: usize) -> Vec<&Arc<PanoramaRecord>> {
        (**self).panoramas_in(bbox, limit)
    }
    fn panoramas_near(&self, center: (f64, f64), radius_m: f64) -> Vec<&Arc<PanoramaRecord>> {
        (**self).panoramas_near(center, radius_m)
    }
    fn candidates(&self, query: &[f32], k: usize, ef: usize) -> anyhow::Result<Vec<&Arc<PanoramaRecord>>> {
        (**self).candidates(query, k, ef)
    }
    fn window_scores(&self, panoramas: &[&Arc<PanoramaRecord>], query: &[f32]) -> anyhow::Result<Vec<Vec<f32>>> {
        (**self).window_scores(panoramas, query)
    }
    fn window_descriptors(&self, panoramas: &[&Arc<PanoramaRecord>]) -> anyhow::Result<Vec<Vec<Vec<f32>>>> {
        (**self).window_descriptors(panoramas)
    }
}

/// The write side, and where readers get their view. Every call may wait on I/O (a catalog commit
/// here, a round trip to a database server elsewhere), so all but [`Store::snapshot`] are async; a
/// write becomes visible in the next snapshot only once it is durable.
pub trait Store: Send + Sync {
    type View: StoreView + 'static;

    /// The current view; hold it for the whole of one search. Never waits for a write.
    fn snapshot(&self) -> Arc<Self::View>;

    /// How the gallery was built.
    fn config(&self) -> GalleryConfig;

    /// Makes one panorama searchable (see [`Store::add_many`]).
    fn add(&self, panorama: IndexedPanorama<'_>) -> impl Future<Output = anyhow::Result<AddOutcome>> + Send;

    /// Makes a batch searchable in one transaction; one outcome per panorama, in input order. A
    /// panorama under a reserved id whose job was cancelled is refused (`JobCancelled`).
    fn add_many(
        &self,
        batch: Vec<IndexedPanorama<'_>>,
    ) -> impl Future<Output = anyhow::Result<Vec<anyhow::Result<AddOutcome>>>> + Send;

    /// Tombstones a live panorama; false when there is none with this id.
    fn delete(&self, id: i64) -> impl Future<Output = anyhow::Result<bool>> + Send;

    /// Stores an upload durably and queues it; false when the image was already indexed or queued
    /// (with the same fields; queued with others, [`EnqueueError::QueuedWithOtherFields`]).
    fn enqueue(&self, upload: Upload<'_>) -> impl Future<Output = Result<(IngestJob, bool), EnqueueError>> + Send;

    fn job(&self, id: i64) -> impl Future<Output = anyhow::Result<Option<IngestJob>>> + Send;

    /// The job that reserved this panorama id, if it came through the ingest queue.
    fn job_for_panorama(&self, panorama_id: i64) -> impl Future<Output = anyhow::Result<Option<IngestJob>>> + Send;

    /// Jobs still to index, oldest first.
    fn queued_jobs(&self) -> impl Future<Output = anyhow::Result<Vec<IngestJob>>> + Send;

    /// The next queued job for this process to index, held for `lease` against other processes
    /// that share the store (a networked store's nodes); None when none is free. A job whose
    /// holder died passes to another once its lease lapses.
    fn claim_job(&self, lease: Duration) -> impl Future<Output = anyhow::Result<Option<IngestJob>>> + Send;

    /// Extends this process's hold on a claimed job to `lease` from now, so a job that takes long
    /// is not taken by another node while it is still being indexed; false when the job is no
    /// longer queued (finished elsewhere, or cancelled).
    fn renew_job(&self, id: i64, lease: Duration) -> impl Future<Output = anyhow::Result<bool>> + Send;

    /// Records how a queued job ended; false when it was no longer queued.
    fn finish_job(&self, id: i64, outcome: Result<(), String>) -> impl Future<Output = anyhow::Result<bool>> + Send;

    /// Cancels the queued job that reserved `panorama_id`; false when there is none. An add under
    /// that id then fails with `JobCancelled`, checked in the add's own transaction.
    fn cancel_queued(&self, panorama_id: i64) -> impl Future<Output = anyhow::Result<bool>> + Send;

    fn queued_job_count(&self) -> impl Future<Output = anyhow::Result<i64>> + Send;

    /// Moves the unsealed windows into an indexed segment; the new segment's id, None when empty.
    fn seal(&self) -> impl Future<Output = anyhow::Result<Option<i64>>> + Send;

    /// Reclaims the rows of tombstoned panoramas.
    fn compact(&self) -> impl Future<Output = anyhow::Result<CompactReport>> + Send;

    /// Checks what the store promises against what it holds; the problems found.
    fn verify(&self) -> impl Future<Output = anyhow::Result<Vec<String>>> + Send;

    fn stats(&self) -> impl Future<Output = anyhow::Result<GalleryStats>> + Send;

    /// The confidence calibration kept for this gallery, as data (JSON) that `search::confidence`
    /// interprets.
    fn stored_calibration(&self) -> impl Future<Output = anyhow::Result<Option<String>>> + Send;

    fn set_stored_calibration(&self, json: &str) -> impl Future<Output = anyhow::Result<()>> + Send;

    /// How the windows were encoded (`per-window` or `shared-map`), once the indexer has said.
    fn window_encoding(&self) -> impl Future<Output = anyhow::Result<Option<String>>> + Send;

    /// Records how the windows are encoded; one encoding for good.
    fn set_window_encoding(&self, encoding: &str) -> impl Future<Output = anyhow::Result<()>> + Send;

    /// Fixes what the gallery's local features are, once for good (the same layout again is a
    /// no-op, another is refused); panoramas may then carry their blobs ([`IndexedPanorama`]).
    fn set_local_layout(&self, layout: &LocalLayout) -> impl Future<Output = anyhow::Result<()>> + Send;

    /// Stores the local features of a live panorama indexed without them (`gallery local-features`).
    fn put_local_features(
        &self,
        panorama: &PanoramaRecord,
        blob: &[u8],
    ) -> impl Future<Output = anyhow::Result<()>> + Send;

    /// A stored image's bytes as ingested, named as a panorama or a job names it (`image_path`,
    /// `image_sha256`): a file in a gallery directory, a row that every node reads in a shared store.
    fn read_image(&self, image_path: &str, image_sha256: &str) -> impl Future<Output = anyhow::Result<Vec<u8>>> + Send;

    /// A stored image to send to a client, named as [`Store::read_image`] names it: a directory's
    /// file, opened (read as it is sent, so a slow reader holds a chunk, not the image), or a
    /// database row's bytes. None when it is gone (purged by the writer beside a read-only reader).
    fn open_image(
        &self,
        image_path: &str,
        image_sha256: &str,
    ) -> impl Future<Output = anyhow::Result<Option<ImageSource>>> + Send;

    /// Whether the store answers now (`/readyz`); a directory always does once open.
    fn ping(&self) -> impl Future<Output = anyhow::Result<()>> + Send {
        async { Ok(()) }
    }
}

/// A stored image as [`Store::open_image`] hands it over.
pub enum ImageSource {
    /// An open file of `len` bytes, at its start.
    File { file: tokio::fs::File, len: u64 },
    /// The bytes themselves.
    Bytes(Vec<u8>),
}

impl ImageSource {
    /// Its length in bytes.
    pub fn len(&self) -> u64 {
        match self {
            Self::File { len, .. } => *len,
            Self::Bytes(bytes) => bytes.len() as u64,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Every byte, in memory, read on the calling thread (a pool's, which then decodes them), so
    /// a job waiting for its turn holds an open file rather than the image.
    pub fn into_bytes_blocking(self) -> std::io::Result<Vec<u8>> {
        use std::io::Read;
        match self {
            Self::File { file, len } => {
                let mut file =
                    file.try_into_std().map_err(|_| std::io::Error::other("the image file is being read"))?;
                let mut bytes = Vec::with_capacity(usize::try_from(len).unwrap_or(0));
                file.read_to_end(&mut bytes)?;
                Ok(bytes)
            }
            Self::Bytes(bytes) => Ok(bytes),
        }
    }
}

/// The embedded store: each call is the `Gallery` method of the same name.
impl Store for Gallery {
    type View = Snapshot;

    fn snapshot(&self) -> Arc<Snapshot> {
        Gallery::snapshot(self)
    }
    fn config(&self) -> GalleryConfig {
        Gallery::config(self)
    }
    fn add(&self, panorama: IndexedPanorama<'_>) -> impl Future<Output = anyhow::Result<AddOutcome>> + Send {
        Gallery::add(self, panorama)
    }
    fn add_many(
        &self,
        batch: Vec<IndexedPanorama<'_>>,
    ) -> impl Future<Output = anyhow::Result<Vec<anyhow::Result<AddOutcome>>>> + Send {
        Gallery::add_many(self, batch)
    }
    fn delete(&self, id: i64) -> impl Future<Output = anyhow::Result<bool>> + Send {
        Gallery::delete(self, id)
    }
    fn enqueue(&self, upload: Upload<'_>) -> impl Future<Output = Result<(IngestJob, bool), EnqueueError>> + Send {
        Gallery::enqueue(self, upload)
    }
    fn job(&self, id: i64) -> impl Future<Output = anyhow::Result<Option<IngestJob>>> + Send {
        Gallery::job(self, id)
    }
    fn job_for_panorama(&self, panorama_id: i64) -> impl Future<Output = anyhow::Result<Option<IngestJob>>> + Send {
        Gallery::job_for_panorama(self, panorama_id)
    }
    fn queued_jobs(&self) -> impl Future<Output = anyhow::Result<Vec<IngestJob>>> + Send {
        Gallery::queued_jobs(self)
    }
    /// The embedded store has one writer, so no lease is needed: the oldest queued job.
    async fn claim_job(&self, _lease: Duration) -> anyhow::Result<Option<IngestJob>> {
        Ok(Gallery::queued_jobs(self).await?.into_iter().next())
    }
    /// Nothing to extend (one writer holds no lease): whether the job is still queued.
    async fn renew_job(&self, id: i64, _lease: Duration) -> anyhow::Result<bool> {
        Ok(Gallery::job(self, id).await?.is_some_and(|job| job.state == JobState::Queued))
    }
    fn finish_job(&self, id: i64, outcome: Result<(), String>) -> impl Future<Output = anyhow::Result<bool>> + Send {
        Gallery::finish_job(self, id, outcome)
    }
    fn cancel_queued(&self, panorama_id: i64) -> impl Future<Output = anyhow::Result<bool>> + Send {
        Gallery::cancel_queued(self, panorama_id)
    }
    fn queued_job_count(&self) -> impl Future<Output = anyhow::Result<i64>> + Send {
        Gallery::queued_job_count(self)
    }
    fn seal(&self) -> impl Future<Output = anyhow::Result<Option<i64>>> + Send {
        Gallery::seal(self)
    }
    fn compact(&self) -> impl Future<Output = anyhow::Result<CompactReport>> + Send {
        Gallery::compact(self)
    }
    fn verify(&self) -> impl Future<Output = anyhow::Result<Vec<String>>> + Send {
        Gallery::verify(self)
    }
    fn stats(&self) -> impl Future<Output = anyhow::Result<GalleryStats>> + Send {
        Gallery::stats(self)
    }
    fn stored_calibration(&self) -> impl Future<Output = anyhow::Result<Option<String>>> + Send {
        Gallery::stored_calibration(self)
    }
    fn set_stored_calibration(&self, json: &str) -> impl Future<Output = anyhow::Result<()>> + Send {
        Gallery::set_stored_calibration(self, json)
    }
    fn window_encoding(&self) -> impl Future<Output = anyhow::Result<Option<String>>> + Send {
        Gallery::window_encoding(self)
    }
    fn set_window_encoding(&self, encoding: &str) -> impl Future<Output = anyhow::Result<()>> + Send {
        Gallery::set_window_encoding(self, encoding)
    }
    fn set_local_layout(&self, layout: &LocalLayout) -> impl Future<Output = anyhow::Result<()>> + Send {
        Gallery::set_local_layout(self, layout)
    }
    fn put_local_features(
        &self,
        panorama: &PanoramaRecord,
        blob: &[u8],
    ) -> impl Future<Output = anyhow::Result<()>> + Send {
        Gallery::put_local_features(self, panorama, blob)
    }
    async fn read_image(&self, image_path: &str, _image_sha256: &str) -> anyhow::Result<Vec<u8>> {
        let path = self.dir().join(image_path);
        tokio::fs::read(&path).await.with_context(|| format!("reading {}", path.display()))
    }
    async fn open_image(&self, image_path: &str, _image_sha256: &str) -> anyhow::Result<Option<ImageSource>> {
        let path = self.dir().join(image_path);
        let file = match tokio::fs::File::open(&path).await {
            Ok(file) => file,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(e).with_context(|| format!("opening {}", path.display())),
        };
        let len = file.metadata().await.with_context(|| format!("reading {}", path.display()))?.len();
        Ok(Some(ImageSource::File { file, len }))
    }
}
