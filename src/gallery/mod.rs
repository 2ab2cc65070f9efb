//! The gallery on disk: a SQLite catalog, immutable memory-mapped descriptor segments with an HNSW
//! graph each, a small mutable head, and the stored panorama images.
//!
//! Layout of a gallery directory:
//! - `catalog.sqlite`: what is indexed (see `migrations/sqlite`); the single source of truth.
//! - `segments/seg-NNNNNN.seg` and `segments/seg-NNNNNN.ann/`: sealed rows and their graph.
//! - `images/ab/<sha256>.<ext>`: each panorama as it was ingested.
//! - `local/`: the windows' local features for re-ranking, when the gallery keeps them ([`local`]).
//! - `LOCK`: held by the one process that may write.
//!
//! Crash safety: a panorama becomes searchable in one catalog transaction that holds all of its
//! window descriptors (the head); sealing writes a segment and its graph, then swaps the rows over
//! in one transaction. Files the catalog does not name are leftovers of a crash and are swept when
//! a writer opens the gallery, so a crash at any point leaves each panorama fully indexed or absent.

mod ann;
mod catalog;
mod checksum;
mod compact;
mod disk;
mod graph;
mod hnsw;
mod jobs;
mod live;
pub mod local;
mod merge;
mod open;
mod preflight;
mod quant;
mod repair;
mod seal;
mod segment;
mod snapshot;
mod store;
mod verify;
mod write;

#[cfg(any(test, feature = "fuzzing"))]
pub(crate) mod fuzz_hooks;

use std::fs::{self, File};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, ensure};
use arc_swap::ArcSwap;
use tokio::sync::Mutex;

pub use ann::{DEFAULT_EF_CONSTRUCTION, GraphCodes};
pub use catalog::PanoramaMeta;
pub use compact::CompactReport;
pub use disk::is_disk_full;
pub use jobs::{EnqueueError, IngestJob, JobCancelled, JobState, Upload, queued_again};
pub use live::LivePanoramas;
pub(crate) use live::bounding_boxes;
pub use local::{LocalLayout, values as local_values};
pub use merge::{MergePolicy, MergeReport};
pub use repair::{Damaged, Encoded, Reencode, RepairReport};
pub use segment::Dtype;
pub use snapshot::{GalleryConfig, PanoramaRecord, Snapshot, WindowSpan};
pub use store::{BBox, ImageSource, LocalFeatureView, SegmentView, Store, StoreView};
pub use verify::{DiskBytes, GalleryStats};
pub use write::{AddOutcome, IndexedPanorama, check_panorama};

use ann::AnnParams;
use catalog::Catalog;

/// The gallery directory used when none is given.
pub const DEFAULT_DIR: &str = "gallery";
const CATALOG: &str = "catalog.sqlite";
const SEGMENTS: &str = "segments";
/// The tables (vocabulary, whitening, head) the encoder id names, carried with the gallery
/// (`encoder::tables`).
const TABLES: &str = "tables";
const IMAGES: &str = "images";
const LOCK: &str = "LOCK";
/// Catalog meta key of the gallery's own confidence calibration.
const CALIBRATION: &str = "calibration";
/// Catalog meta key of how the windows were encoded.
const WINDOW_ENCODING: &str = "window_encoding";
/// The head is sealed into a segment once it holds this many windows.
pub const DEFAULT_SEAL_THRESHOLD: usize = 4096;

/// Whether this process may change the gallery.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// Search only; any number of readers may run beside the writer.
    ReadOnly,
    /// Take the gallery's exclusive write lock, sweep crash leftovers, accept writes.
    Write,
}

pub struct Gallery {
    dir: PathBuf,
    catalog: Catalog,
    current: ArcSwap<Snapshot>,
    access: Access,
    /// Serialises catalog writes and snapshot swaps.
    write_lock: Mutex<()>,
    /// One seal or compaction at a time; searches and adds continue meanwhile.
    seal_lock: Mutex<()>,
    ann_params: AnnParams,
    seal_threshold: usize,
    merge_policy: MergePolicy,
    /// The catalog's `data_version` the current snapshot was read at (see `refresh`).
    seen_data_version: std::sync::atomic::AtomicI64,
    _lock_file: Option<File>,
}

impl Gallery {
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn config(&self) -> GalleryConfig {
        self.snapshot().config().clone()
    }

    /// The confidence calibration stored for this gallery, as data (JSON) that `search::confidence`
    /// interprets; None when none was stored.
    pub async fn stored_calibration(&self) -> anyhow::Result<Option<String>> {
        self.catalog.meta(CALIBRATION).await
    }

    /// Stores a confidence calibration (JSON, see `search::confidence::store`), replacing any.
    pub async fn set_stored_calibration(&self, json: &str) -> anyhow::Result<()> {
        self.ensure_writable()?;
        self.catalog.set_meta(CALIBRATION, json).await
    }

    /// The current view; hold it for the whole of one search.
    pub fn snapshot(&self) -> Arc<Snapshot> {
        self.current.load_full()
    }

    pub fn set_seal_threshold(&mut self, windows: usize) {
        self.seal_threshold = windows.max(1);
    }

    pub fn set_merge_policy(&mut self, policy: MergePolicy) {
        self.merge_policy = policy;
    }

    /// What the graphs of segments sealed from now on walk on (int8 codes by default, or the
    /// segment's own rows).
    pub fn set_graph_codes(&mut self, codes: GraphCodes) {
        self.ann_params.codes = codes;
    }

    /// The candidate list kept while inserting into the graphs of segments sealed from now on
    /// (`DEFAULT_EF_CONSTRUCTION`): smaller builds faster and finds a little less.
    pub fn set_ef_construction(&mut self, ef_construction: usize) {
        self.ann_params.ef_construction = ef_construction.max(1);
    }

    /// How the windows were encoded (`per-window` or `shared-map`), once the indexer has said.
    pub async fn window_encoding(&self) -> anyhow::Result<Option<String>> {
        self.catalog.meta(WINDOW_ENCODING).await
    }

    /// Records how the windows are encoded; a gallery keeps one encoding for good.
    pub async fn set_window_encoding(&self, encoding: &str) -> anyhow::Result<()> {
        self.ensure_writable()?;
        self.catalog.set_meta_once(WINDOW_ENCODING, encoding).await.context("window encoding")
    }

    /// The stored image of a panorama.
    pub fn image_path(&self, panorama: &PanoramaRecord) -> PathBuf {
        self.dir.join(&panorama.image_path)
    }

    /// Whether `dir` holds a gallery (a catalog), before anything opens or creates one.
    pub fn exists(dir: &Path) -> bool {
        dir.join(CATALOG).exists()
    }

    /// Closes a gallery that was created by this run and received nothing (every input failed),
    /// and removes what creating it wrote: the catalog, `segments/`, `images/`, `tables/`, `local/`,
    /// `LOCK`, and `dir` itself when that leaves it empty and it can go (a volume's mount point stays).
    /// Otherwise the next run would find an empty gallery whose settings (encoder, windows) nobody
    /// chose, and refuse other ones. Refuses a gallery that holds a panorama or a job.
    pub async fn discard_empty(self) -> anyhow::Result<()> {
        self.ensure_writable()?;
        let stats = self.stats().await?;
        ensure!(
            stats.panoramas == 0 && self.catalog.queued_jobs().await?.is_empty(),
            "gallery {} is not empty",
            self.dir.display()
        );
        self.catalog.close().await;
        let dir = self.dir.clone();
        drop(self);
        for name in [CATALOG, "catalog.sqlite-wal", "catalog.sqlite-shm", SEGMENTS, IMAGES, TABLES, local::DIR, LOCK] {
            remove_quietly(&dir.join(name));
        }
        // Best effort: a mount point (a Docker volume) cannot be removed, and an empty directory
        // left behind is no gallery.
        if fs::read_dir(&dir).is_ok_and(|mut entries| entries.next().is_none())
            && let Err(err) = fs::remove_dir(&dir)
        {
            tracing::debug!(dir = %dir.display(), error = %err, "empty gallery directory kept");
        }
        Ok(())
    }

    /// Closes the catalog's connections, which checkpoints its WAL into the main file: a command
    /// that ends cleanly leaves one catalog file, not a WAL the next open must replay (dropping the
    /// pool as the runtime shuts down does not reliably do this).
    pub async fn close(self) {
        self.catalog.close().await;
    }

    fn ensure_writable(&self) -> anyhow::Result<()> {
        ensure!(self.access == Access::Write, "gallery {} is open read-only", self.dir.display());
        Ok(())
    }
}

fn remove_quietly(path: &Path) {
    let result = if path.is_dir() { fs::remove_dir_all(path) } else { fs::remove_file(path) };
    if let Err(err) = result
        && err.kind() != std::io::ErrorKind::NotFound
    {
        tracing::warn!(path = %path.display(), %err, "could not remove");
    }
}
