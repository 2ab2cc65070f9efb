//! The store the service runs over: the embedded gallery (a directory) or PostgreSQL + pgvector
//! (shared by several nodes), chosen at start by `--database-url`.
//!
//! An enum rather than a type parameter: generic handlers would put `S: Store` on `AppState`, on
//! every handler and middleware and on the route table, and compile the whole API once per store.
//! Here handlers stay as they are and call the `Store` trait; the dispatch is this file alone, and
//! it only delegates (no SQL, no files).

use std::sync::Arc;
use std::time::Duration;

use crate::gallery::{
    AddOutcome, BBox, CompactReport, EnqueueError, Gallery, GalleryConfig, GalleryStats, ImageSource, IndexedPanorama,
    IngestJob, LocalFeatureView, LocalLayout, PanoramaRecord, Snapshot, Store, StoreView, Upload,
};
use crate::pgstore::{PgStore, PgView};

pub enum ServedStore {
    Embedded(Gallery),
    Postgres(PgStore),
}

/// One view of either store, held for the whole of one search.
pub enum ServedView {
    Embedded(Arc<Snapshot>),
    Postgres(Arc<PgView>),
}

/// The same expression over whichever store (or view) it is.
macro_rules! each {
    ($on:expr, $s:ident => $body:expr) => {
        match $on {
            Self::Embedded($s) => $body,
            Self::Postgres($s) => $body,
        }
    };
}

impl ServedStore {
    /// Other processes share this store (and enqueue jobs into it), so the ingest worker also
    /// looks for work on its own, not only when this node's uploads wake it.
    pub fn is_shared(&self) -> bool {
        matches!(self, Self::Postgres(_))
    }

    /// One merge of the embedded gallery's segments, if its policy picks any (see
    /// `gallery::MergePolicy`); true when one ran. A database keeps one index and merges nothing.
    pub async fn merge_once(&self) -> anyhow::Result<bool> {
        match self {
            Self::Embedded(g) => Ok(g.merge_once().await?.is_some()),
            Self::Postgres(_) => Ok(false),
        }
    }

    /// A read-only embedded gallery loads what its writer has committed since (see
    /// `Gallery::refresh`); true when the view changed. A database is read live already.
    pub async fn refresh(&self) -> anyhow::Result<bool> {
        match self {
            Self::Embedded(g) => g.refresh().await,
            Self::Postgres(_) => Ok(false),
        }
    }

    /// Which store it is, for log lines.
    pub fn kind(&self) -> &'static str {
        match self {
            Self::Embedded(_) => "directory",
            Self::Postgres(_) => "postgres",
        }
    }
}

impl ServedView {
    /// Sealed segments (a database has none: its index is one table's).
    pub fn segment_count(&self) -> usize {
        match self {
            Self::Embedded(s) => s.segment_count(),
            Self::Postgres(_) => 0,
        }
    }
}

impl LocalFeatureView for ServedView {
    fn local_layout(&self) -> Option<&LocalLayout> {
        each!(self, v => v.local_layout())
    }
    fn local_windows(&self, wanted: &[(&PanoramaRecord, u32)]) -> anyhow::Result<Vec<Option<Vec<i8>>>> {
        each!(self, v => v.local_windows(wanted))
    }
    fn local_blob(&self, panorama: &PanoramaRecord) -> anyhow::Result<Option<Vec<u8>>> {
        each!(self, v => v.local_blob(panorama))
    }
}

impl StoreView for ServedView {
    fn config(&self) -> &GalleryConfig {
        each!(self, v => v.config())
    }
    fn dim(&self) -> Option<usize> {
        each!(self, v => v.dim())
    }
    fn panorama(&self, id: i64) -> Option<&Arc<PanoramaRecord>> {
        each!(self, v => v.panorama(id))
    }
    fn panoramas(&self) -> Box<dyn Iterator<Item = &Arc<PanoramaRecord>> + '_> {
        each!(self, v => v.panoramas())
    }
    fn panorama_count(&self) -> usize {
        each!(self, v => v.panorama_count())
    }
    fn live_window_count(&self) -> usize {
        each!(self, v => v.live_window_count())
    }
    fn panoramas_in(&self, bbox: Option<BBox>, limit: usize) -> Vec<&Arc<PanoramaRecord>> {
        each!(self, v => v.panoramas_in(bbox, limit))
    }
    fn panoramas_near(&self, center: (f64, f64), radius_m: f64) -> Vec<&Arc<PanoramaRecord>> {
        each!(self, v => v.panoramas_near(center, radius_m))
    }
    fn candidates(&self, query: &[f32], k: usize, ef: usize) -> anyhow::Result<Vec<&Arc<PanoramaRecord>>> {
        each!(self, v => v.candidates(query, k, ef))
    }
    fn window_scores(&self, panoramas: &[&Arc<PanoramaRecord>], query: &[f32]) -> anyhow::Result<Vec<Vec<f32>>> {
        each!(self, v => v.window_scores(panoramas, query))
    }
    fn window_descriptors(&self, panoramas: &[&Arc<PanoramaRecord>]) -> anyhow::Result<Vec<Vec<Vec<f32>>>> {
        each!(self, v => v.window_descriptors(panoramas))
    }
}

impl Store for ServedStore {
    type View = ServedView;

    fn snapshot(&self) -> Arc<ServedView> {
        Arc::new(match self {
            Self::Embedded(g) => ServedView::Embedded(Store::snapshot(g)),
            Self::Postgres(s) => ServedView::Postgres(s.snapshot()),
        })
    }
    fn config(&self) -> GalleryConfig {
        each!(self, s => Store::config(s))
    }
    async fn add(&self, panorama: IndexedPanorama<'_>) -> anyhow::Result<AddOutcome> {
        each!(self, s => Store::add(s, panorama).await)
    }
    async fn add_many(&self, batch: Vec<IndexedPanorama<'_>>) -> anyhow::Result<Vec<anyhow::Result<AddOutcome>>> {
        each!(self, s => Store::add_many(s, batch).await)
    }
    async fn delete(&self, id: i64) -> anyhow::Result<bool> {
        each!(self, s => Store::delete(s, id).await)
    }
    async fn enqueue(&self, upload: Upload<'_>) -> Result<(IngestJob, bool), EnqueueError> {
        each!(self, s => Store::enqueue(s, upload).await)
    }
    async fn job(&self, id: i64) -> anyhow::Result<Option<IngestJob>> {
        each!(self, s => Store::job(s, id).await)
    }
    async fn job_for_panorama(&self, panorama_id: i64) -> anyhow::Result<Option<IngestJob>> {
        each!(self, s => Store::job_for_panorama(s, panorama_id).await)
    }
    async fn queued_jobs(&self) -> anyhow::Result<Vec<IngestJob>> {
        each!(self, s => Store::queued_jobs(s).await)
    }
    async fn claim_job(&self, lease: Duration) -> anyhow::Result<Option<IngestJob>> {
        each!(self, s => Store::claim_job(s, lease).await)
    }
    async fn renew_job(&self, id: i64, lease: Duration) -> anyhow::Result<bool> {
        each!(self, s => Store::renew_job(s, id, lease).await)
    }
    async fn finish_job(&self, id: i64, outcome: Result<(), String>) -> anyhow::Result<bool> {
        each!(self, s => Store::finish_job(s, id, outcome).await)
    }
    async fn cancel_queued(&self, panorama_id: i64) -> anyhow::Result<bool> {
        each!(self, s => Store::cancel_queued(s, panorama_id).await)
    }
    async fn queued_job_count(&self) -> anyhow::Result<i64> {
        each!(self, s => Store::queued_job_count(s).await)
    }
    async fn seal(&self) -> anyhow::Result<Option<i64>> {
        each!(self, s => Store::seal(s).await)
    }
    async fn compact(&self) -> anyhow::Result<CompactReport> {
        each!(self, s => Store::compact(s).await)
    }
    async fn verify(&self) -> anyhow::Result<Vec<String>> {
        each!(self, s => Store::verify(s).await)
    }
    async fn stats(&self) -> anyhow::Result<GalleryStats> {
        each!(self, s => Store::stats(s).await)
    }
    async fn stored_calibration(&self) -> anyhow::Result<Option<String>> {
        each!(self, s => Store::stored_calibration(s).await)
    }
    async fn set_stored_calibration(&self, json: &str) -> anyhow::Result<()> {
        each!(self, s => Store::set_stored_calibration(s, json).await)
    }
    async fn window_encoding(&self) -> anyhow::Result<Option<String>> {
        each!(self, s => Store::window_encoding(s).await)
    }
    async fn set_window_encoding(&self, encoding: &str) -> anyhow::Result<()> {
        each!(self, s => Store::set_window_encoding(s, encoding).await)
    }
    async fn set_local_layout(&self, layout: &LocalLayout) -> anyhow::Result<()> {
        each!(self, s => Store::set_local_layout(s, layout).await)
    }
    async fn put_local_features(&self, panorama: &PanoramaRecord, blob: &[u8]) -> anyhow::Result<()> {
        each!(self, s => Store::put_local_features(s, panorama, blob).await)
    }
    async fn read_image(&self, image_path: &str, image_sha256: &str) -> anyhow::Result<Vec<u8>> {
        each!(self, s => Store::read_image(s, image_path, image_sha256).await)
    }
    async fn open_image(&self, image_path: &str, image_sha256: &str) -> anyhow::Result<Option<ImageSource>> {
        each!(self, s => Store::open_image(s, image_path, image_sha256).await)
    }
    async fn ping(&self) -> anyhow::Result<()> {
        each!(self, s => Store::ping(s).await)
    }
}
