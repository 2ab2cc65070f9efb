//! The gallery on disk: a SQLite catalog, immutable memory-mapped descriptor segments with an HNSW
//! graph each, a small mutable head, and the stored panorama images.
//!
//! Layout of a gallery directory:
//! - `catalog.sqlite`: what is indexed (see `migrations/sqlite`); the single source of truth.
//! - `segments/seg-NNNNNN.seg` and `segments/seg-NNNNNN.ann/`: sealed rows and their graph.
//! - `images/ab/<sha256>.<ext>`: each panorama as it was ingested.
//! - `LOCK`: held by the one process that may write.
//!
//! Crash safety: a panorama becomes searchable in one catalog transaction that holds all of its
//! window descriptors (the head); sealing writes a segment and its graph, then swaps the rows over
//! in one transaction. Files the catalog does not name are leftovers of a crash and are swept when
//! a writer opens the gallery, so a crash at any point leaves each panorama fully indexed or absent.

pub mod ann;
pub mod catalog;
mod disk;
pub mod jobs;
pub mod segment;
pub mod snapshot;

use std::collections::{BTreeMap, HashSet};
use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, bail, ensure};
use arc_swap::ArcSwap;
use serde::Serialize;
use tokio::sync::Mutex;

pub use ann::{AnnIndex, AnnParams};
pub use catalog::{Catalog, NewPanorama, PanoramaMeta, PanoramaRow};
pub use disk::is_disk_full;
pub use jobs::{IngestJob, JobState, Upload};
pub use segment::{Dtype, Segment, SegmentWriter};
pub use snapshot::{GalleryConfig, HeadEntry, PanoramaRecord, SealedSegment, Snapshot, WindowSpan};

use crate::durable;
use crate::encoder::EncoderId;
use crate::search::confidence::{self, Calibration};
use crate::windows::Window;
use catalog::{Inserted, RowAssignment, WindowLocation};

/// The gallery directory used when none is given.
pub const DEFAULT_DIR: &str = "gallery";
const CATALOG: &str = "catalog.sqlite";
const SEGMENTS: &str = "segments";
const IMAGES: &str = "images";
const LOCK: &str = "LOCK";
/// Catalog meta key of the gallery's own confidence calibration.
const CALIBRATION: &str = "calibration";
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

/// What adding a panorama did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(tag = "outcome", content = "panorama_id", rename_all = "snake_case")]
pub enum AddOutcome {
    Added(i64),
    /// A live panorama already has this image (same sha256); nothing changed.
    Duplicate(i64),
}

impl AddOutcome {
    pub fn panorama_id(self) -> i64 {
        match self {
            Self::Added(id) | Self::Duplicate(id) => id,
        }
    }
}

/// An image file in the gallery, and whether this call wrote it (rather than finding it there).
struct StoredImage {
    /// Relative to the gallery directory.
    path: String,
    created: bool,
}

/// A panorama ready to store: its metadata, encoded image bytes, windows and their descriptors.
pub struct IndexedPanorama<'a> {
    pub meta: PanoramaMeta,
    pub width: u32,
    pub height: u32,
    pub image_bytes: &'a [u8],
    /// File extension of the stored image, e.g. `jpg`.
    pub image_extension: &'a str,
    pub image_sha256: String,
    pub windows: &'a [Window],
    /// One unit-length descriptor per window, from the gallery's encoder.
    pub descriptors: &'a [Vec<f32>],
    /// The id its ingest job reserved (see [`Gallery::enqueue`]); None for a fresh id.
    pub reserved_id: Option<i64>,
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
    _lock_file: Option<File>,
}

impl Gallery {
    /// Opens the gallery in `dir`. With `create`, a missing gallery is created with that
    /// configuration, and an existing one must have been built with the same.
    pub async fn open(dir: &Path, access: Access, create: Option<&GalleryConfig>) -> anyhow::Result<Self> {
        let catalog_path = dir.join(CATALOG);
        if !catalog_path.exists() && (create.is_none() || access == Access::ReadOnly) {
            bail!("{} is not a gallery (no {CATALOG}); build one with `panoloc index`", dir.display());
        }
        let lock_file = match access {
            Access::Write => {
                for sub in [SEGMENTS, IMAGES] {
                    fs::create_dir_all(dir.join(sub)).with_context(|| format!("creating {}", dir.display()))?;
                }
                let file = File::options().create(true).truncate(false).write(true).open(dir.join(LOCK))?;
                if file.try_lock().is_err() {
                    bail!("gallery {} is open for writing by another process", dir.display());
                }
                Some(file)
            }
            Access::ReadOnly => None,
        };
        let catalog = Catalog::open(&catalog_path, access == Access::Write).await?;
        // A crash while a new gallery records its settings leaves some of them; finish recording then.
        let built = catalog.meta("encoder").await?.is_some()
            && catalog.meta("windows").await?.is_some()
            && catalog.meta("dtype").await?.is_some();
        let config = match create {
            Some(config) if access == Access::Write && !built => {
                config.windows.validate()?;
                catalog.set_meta_once("encoder", &config.encoder.0).await?;
                catalog.set_meta_once("windows", &serde_json::to_string(&config.windows)?).await?;
                catalog.set_meta_once("dtype", &serde_json::to_string(&config.dtype)?).await?;
                config.clone()
            }
            _ => read_config(&catalog).await?,
        };
        if let Some(asked) = create
            && asked != &config
        {
            bail!(
                "gallery {} was built with encoder {} and windows {}; asked for encoder {} and windows {}",
                dir.display(),
                config.encoder,
                serde_json::to_string(&config.windows)?,
                asked.encoder,
                serde_json::to_string(&asked.windows)?
            );
        }
        if access == Access::Write {
            sweep_leftovers(dir, &catalog).await?;
        }
        let snapshot = load_snapshot(dir, &catalog, Arc::new(config)).await?;
        Ok(Self {
            dir: dir.to_path_buf(),
            catalog,
            current: ArcSwap::from_pointee(snapshot),
            access,
            write_lock: Mutex::new(()),
            seal_lock: Mutex::new(()),
            ann_params: AnnParams::default(),
            seal_threshold: DEFAULT_SEAL_THRESHOLD,
            _lock_file: lock_file,
        })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn config(&self) -> GalleryConfig {
        self.snapshot().config().clone()
    }

    /// What a confidence calibration must have been fitted for to apply here.
    pub fn calibration_key(&self) -> String {
        let config = self.config();
        format!("{} {}", config.encoder, serde_json::to_string(&config.windows).unwrap_or_default())
    }

    /// The gallery's own confidence calibration, else the built-in one when it fits this gallery.
    pub async fn calibration(&self) -> anyhow::Result<Option<Calibration>> {
        let key = self.calibration_key();
        if let Some(json) = self.catalog.meta(CALIBRATION).await? {
            let own: Calibration = serde_json::from_str(&json).context("reading the stored calibration")?;
            if own.fitted_for == key {
                return Ok(Some(own));
            }
        }
        Ok(confidence::builtin(&key))
    }

    /// Stores a calibration fitted on held-out queries against this gallery's configuration.
    pub async fn set_calibration(&self, calibration: &Calibration) -> anyhow::Result<()> {
        self.ensure_writable()?;
        ensure!(
            calibration.fitted_for == self.calibration_key(),
            "the calibration was fitted for another configuration"
        );
        self.catalog.set_meta(CALIBRATION, &serde_json::to_string(calibration)?).await
    }

    /// The current view; hold it for the whole of one search.
    pub fn snapshot(&self) -> Arc<Snapshot> {
        self.current.load_full()
    }

    pub fn set_seal_threshold(&mut self, windows: usize) {
        self.seal_threshold = windows.max(1);
    }

    pub fn catalog(&self) -> &Catalog {
        &self.catalog
    }

    /// The stored image of a panorama.
    pub fn image_path(&self, panorama: &PanoramaRecord) -> PathBuf {
        self.dir.join(&panorama.image_path)
    }

    fn ensure_writable(&self) -> anyhow::Result<()> {
        ensure!(self.access == Access::Write, "gallery {} is open read-only", self.dir.display());
        Ok(())
    }

    /// Stores the image, then makes the panorama searchable in one transaction. Seals the head
    /// when it has grown past the threshold.
    pub async fn add(&self, panorama: IndexedPanorama<'_>) -> anyhow::Result<AddOutcome> {
        self.add_many(vec![panorama]).await?.pop().expect("one outcome per panorama")
    }

    /// Adds a batch of panoramas: checks each and stores its image as [`Gallery::add`] does, then
    /// makes them all searchable in one catalog transaction and one snapshot swap, and seals once
    /// if the head reached the threshold (so a segment may pass it by up to one batch). Outcomes
    /// are in input order; a panorama that fails is left out without failing the others. An image
    /// that a live panorama or an earlier panorama of the batch already has is a duplicate.
    pub async fn add_many(&self, batch: Vec<IndexedPanorama<'_>>) -> anyhow::Result<Vec<anyhow::Result<AddOutcome>>> {
        self.ensure_writable()?;
        let config = self.config();
        let mut dim = self.snapshot().dim();
        let mut outcomes: Vec<Option<anyhow::Result<AddOutcome>>> = Vec::with_capacity(batch.len());
        for panorama in &batch {
            let checked = check_panorama(panorama, &config, dim);
            if checked.is_ok() {
                dim = dim.or_else(|| panorama.descriptors.first().map(Vec::len));
            }
            outcomes.push(checked.err().map(Err));
        }

        let _guard = self.write_lock.lock().await;
        let mut news = Vec::new();
        let mut stored = Vec::new();
        let mut windows = Vec::new();
        let mut positions = Vec::new();
        for (i, panorama) in batch.iter().enumerate() {
            if outcomes[i].is_some() {
                continue;
            }
            let image = match self.store_image(panorama.image_bytes, &panorama.image_sha256, panorama.image_extension) {
                Ok(image) => image,
                Err(err) => {
                    outcomes[i] = Some(Err(err));
                    continue;
                }
            };
            news.push(NewPanorama {
                meta: panorama.meta.clone(),
                width: panorama.width,
                height: panorama.height,
                image_sha256: panorama.image_sha256.clone(),
                image_path: image.path.clone(),
                reserved_id: panorama.reserved_id,
            });
            stored.push(image);
            windows.push(
                panorama
                    .windows
                    .iter()
                    .zip(panorama.descriptors)
                    .map(|(w, d)| (w.index, w.yaw_deg, w.fov_deg, d.as_slice()))
                    .collect::<Vec<_>>(),
            );
            positions.push(i);
        }
        let inserts: Vec<_> = news.iter().zip(&windows).map(|(n, w)| (n, w.as_slice())).collect();
        // The snapshot changes only after the commit, so a failed one leaves memory equal to disk.
        let inserted = match self.catalog.insert_panoramas(&inserts).await {
            Ok(inserted) => inserted,
            Err(err) => {
                stored.iter().for_each(|image| self.discard_new_image(image));
                return Err(err);
            }
        };
        for (image, result) in stored.iter().zip(&inserted) {
            if result.is_err() {
                self.discard_new_image(image);
            }
        }
        let mut next = (*self.snapshot()).clone();
        for (i, result) in positions.into_iter().zip(inserted) {
            outcomes[i] = Some(match result {
                Ok(Inserted::Existing(id)) => Ok(AddOutcome::Duplicate(id)),
                Ok(Inserted::Added(row)) => {
                    let panorama = &batch[i];
                    let count = panorama.windows.len() as u32;
                    let values = panorama.descriptors.concat();
                    let dim = values.len() / count as usize;
                    next.panoramas.insert(row.id, Arc::new(record_from_row(&row, WindowSpan::Head { count })?));
                    next.head.insert(row.id, Arc::new(HeadEntry { panorama_id: row.id, dim, values }));
                    Ok(AddOutcome::Added(row.id))
                }
                Err(err) => Err(err),
            });
        }
        let head_windows: usize = next.head.values().map(|e| e.values.len() / e.dim).sum();
        self.current.store(Arc::new(next));
        drop(_guard);
        // The batch has committed: a failed seal (a full disk) leaves it in the head, searchable, and
        // must not be reported as a failed add. The next add tries again.
        if head_windows >= self.seal_threshold
            && let Err(err) = self.seal().await
        {
            tracing::warn!(error = %format!("{err:#}"), "sealing the head failed; it stays in the catalog");
        }
        Ok(outcomes.into_iter().map(|o| o.expect("every panorama has an outcome")).collect())
    }

    fn store_image(&self, bytes: &[u8], sha256: &str, extension: &str) -> anyhow::Result<StoredImage> {
        ensure!(sha256.len() == 64 && sha256.bytes().all(|b| b.is_ascii_hexdigit()), "bad sha256 {sha256:?}");
        ensure!(
            !extension.is_empty() && extension.bytes().all(|b| b.is_ascii_alphanumeric()),
            "bad extension {extension:?}"
        );
        let relative = format!("{IMAGES}/{}/{sha256}.{}", &sha256[..2], extension.to_ascii_lowercase());
        let path = self.dir.join(&relative);
        let created = !path.exists();
        if created {
            fs::create_dir_all(path.parent().expect("has a parent"))?;
            durable::write_atomic(&path, |f| Ok(f.write_all(bytes)?))?;
        }
        Ok(StoredImage { path: relative, created })
    }

    /// Removes an image this process just stored when the transaction that would have named it
    /// failed. Under the write lock, so nothing else can have started to use the file.
    fn discard_new_image(&self, image: &StoredImage) {
        if image.created {
            remove_quietly(&self.dir.join(&image.path));
        }
    }

    /// Tombstones a panorama: it leaves search at once; compaction reclaims its rows later.
    pub async fn delete(&self, id: i64) -> anyhow::Result<bool> {
        self.ensure_writable()?;
        let _guard = self.write_lock.lock().await;
        if !self.catalog.tombstone(id).await? {
            return Ok(false);
        }
        let mut next = (*self.snapshot()).clone();
        next.panoramas.remove(&id);
        next.head.remove(&id);
        self.current.store(Arc::new(next));
        Ok(true)
    }

    /// Writes the head into a new sealed segment with its graph. Returns the segment id, or None
    /// when the head was empty.
    pub async fn seal(&self) -> anyhow::Result<Option<i64>> {
        self.ensure_writable()?;
        let _seal = self.seal_lock.lock().await;
        let snapshot = self.snapshot();
        let entries: Vec<Arc<HeadEntry>> = snapshot.head().cloned().collect();
        if entries.is_empty() {
            return Ok(None);
        }
        let mut sources = Vec::new();
        for entry in &entries {
            let panorama = snapshot.panorama(entry.panorama_id).context("head entry without a panorama")?;
            let windows = snapshot.windows_of(panorama)?;
            for (w, row) in windows.iter().zip(entry.rows()) {
                sources.push((entry.panorama_id, w.index, row.to_vec()));
            }
        }
        let id = self.write_segment(&snapshot, sources, &[]).await?;
        Ok(Some(id))
    }

    /// Writes `rows` (panorama, window index, descriptor; each panorama's windows together and in
    /// order) as a new segment with its graph, then publishes it and retires `retired`.
    async fn write_segment(
        &self,
        snapshot: &Snapshot,
        rows: Vec<(i64, u32, Vec<f32>)>,
        retired: &[i64],
    ) -> anyhow::Result<i64> {
        let config = snapshot.config().clone();
        let dim = rows.first().map(|r| r.2.len()).unwrap_or(1);
        let (seg_rel, ann_rel) = self.next_segment_names(snapshot);
        let (seg_path, ann_path) = (self.dir.join(&seg_rel), self.dir.join(&ann_rel));
        let params = self.ann_params;
        let dtype = config.dtype;
        let encoder: EncoderId = config.encoder.clone();
        let files = [self.dir.join(&seg_rel), self.dir.join(&ann_rel)];
        let written = tokio::task::spawn_blocking(move || -> anyhow::Result<_> {
            let mut writer = SegmentWriter::create(&seg_path, &encoder, dim, dtype)?;
            for (_, _, v) in &rows {
                writer.push(v)?;
            }
            writer.finish()?;
            let refs: Vec<&[f32]> = rows.iter().map(|r| r.2.as_slice()).collect();
            let ann = if refs.is_empty() { None } else { Some(AnnIndex::build(&refs, params)?) };
            if let Some(ann) = &ann {
                ann.dump(&ann_path)?;
            }
            Ok((Segment::open(&seg_path)?, ann, rows))
        })
        .await
        .context("the sealing thread panicked")
        .and_then(|written| written);
        let (segment, ann, rows) = match written {
            Ok(written) => written,
            Err(err) => {
                // Nothing names these files yet: left behind, they would hold the space a full disk
                // needs back, and `verify` would report them.
                remove_segment_files(&files);
                return Err(err);
            }
        };
        let assignments: Vec<RowAssignment> = rows
            .iter()
            .enumerate()
            .map(|(row, (panorama_id, window_index, _))| RowAssignment {
                panorama_id: *panorama_id,
                window_index: *window_index,
                row: row as u32,
            })
            .collect();

        let _guard = self.write_lock.lock().await;
        // Tombstones whose rows all lived in the retired segments go with them.
        let moved: HashSet<i64> = rows.iter().map(|r| r.0).collect();
        let mut purged = Vec::new();
        if !retired.is_empty() {
            for p in self.catalog.panoramas().await? {
                if p.state == "deleted" && !moved.contains(&p.id) {
                    purged.push(p);
                }
            }
        }
        let purged_ids: Vec<i64> = purged.iter().map(|p| p.id).collect();
        let ann_dir = ann.as_ref().map(|_| ann_rel.as_str());
        let segment_id = match self.catalog.publish_segment(&seg_rel, ann_dir, &assignments, retired, &purged_ids).await
        {
            Ok(id) => id,
            Err(err) => {
                drop((segment, ann));
                remove_segment_files(&files);
                return Err(err);
            }
        };

        let mut next = (*self.snapshot()).clone();
        let owners: Vec<(i64, u32)> = rows.iter().map(|r| (r.0, r.1)).collect();
        let mut first_rows: BTreeMap<i64, (u32, u32)> = BTreeMap::new();
        for (row, (panorama_id, _)) in owners.iter().enumerate() {
            let e = first_rows.entry(*panorama_id).or_insert((row as u32, 0));
            e.1 += 1;
        }
        for (panorama_id, (first_row, count)) in first_rows {
            next.head.remove(&panorama_id);
            if let Some(record) = next.panoramas.get(&panorama_id) {
                let mut record = (**record).clone();
                record.windows = WindowSpan::Segment { segment_id, first_row, count };
                next.panoramas.insert(panorama_id, Arc::new(record));
            }
        }
        for id in retired {
            next.segments.remove(id);
        }
        let files = files.to_vec();
        next.segments.insert(segment_id, Arc::new(SealedSegment { id: segment_id, data: segment, ann, owners, files }));
        self.current.store(Arc::new(next));
        drop(_guard);
        self.remove_unreferenced_images(&purged).await?;
        Ok(segment_id)
    }

    /// Removes the stored images of purged panoramas, unless a remaining panorama (the same image
    /// ingested again) still uses the file. Under the write lock, so no add can race it.
    async fn remove_unreferenced_images(&self, purged: &[PanoramaRow]) -> anyhow::Result<()> {
        if purged.is_empty() {
            return Ok(());
        }
        let _guard = self.write_lock.lock().await;
        let mut used: HashSet<String> = self.catalog.panoramas().await?.into_iter().map(|p| p.image_path).collect();
        used.extend(jobs::queued_images(&self.catalog).await?);
        for p in purged.iter().filter(|p| !used.contains(&p.image_path)) {
            remove_quietly(&self.dir.join(&p.image_path));
        }
        Ok(())
    }

    /// File names for a new segment that no catalog row or file on disk uses yet.
    fn next_segment_names(&self, snapshot: &Snapshot) -> (String, String) {
        let mut n = snapshot.segments().map(|s| s.id).max().unwrap_or(0) + 1;
        loop {
            let (seg, ann) = (format!("{SEGMENTS}/seg-{n:06}.seg"), format!("{SEGMENTS}/seg-{n:06}.ann"));
            if !self.dir.join(&seg).exists() && !self.dir.join(&ann).exists() {
                return (seg, ann);
            }
            n += 1;
        }
    }

    /// Rewrites every sealed segment that holds tombstoned rows (or all of them, when there are
    /// several) into one, and purges tombstones. Searches continue on the old segments meanwhile.
    pub async fn compact(&self) -> anyhow::Result<CompactReport> {
        self.ensure_writable()?;
        self.seal().await?;
        let _seal = self.seal_lock.lock().await;
        let snapshot = self.snapshot();
        let segments: Vec<Arc<SealedSegment>> = snapshot.segments().cloned().collect();
        let dead_rows: usize =
            segments.iter().map(|s| s.owners.iter().filter(|(p, _)| !snapshot.is_live(*p)).count()).sum();
        let mut report = CompactReport { segments_before: segments.len(), dead_rows, ..Default::default() };
        let head_purged = {
            let _guard = self.write_lock.lock().await;
            self.catalog.purge_head_tombstones().await?
        };
        self.remove_unreferenced_images(&head_purged).await?;
        report.purged_panoramas += head_purged.len();
        if segments.len() <= 1 && dead_rows == 0 {
            report.segments_after = segments.len();
            return Ok(report);
        }
        let mut rows = Vec::new();
        for segment in &segments {
            for (row, &(panorama_id, window_index)) in segment.owners.iter().enumerate() {
                if snapshot.is_live(panorama_id) {
                    rows.push((panorama_id, window_index, segment.data.row(row)));
                }
            }
        }
        let retired: Vec<i64> = segments.iter().map(|s| s.id).collect();
        let before = self.catalog.panoramas().await?.len();
        if rows.is_empty() {
            // Nothing live is left: retire the segments without writing an empty one.
            let _guard = self.write_lock.lock().await;
            let dead: Vec<PanoramaRow> =
                self.catalog.panoramas().await?.into_iter().filter(|p| p.state == "deleted").collect();
            self.catalog.retire_segments(&retired, &dead.iter().map(|p| p.id).collect::<Vec<_>>()).await?;
            let mut next = (*self.snapshot()).clone();
            for id in &retired {
                next.segments.remove(id);
            }
            self.current.store(Arc::new(next));
            drop(_guard);
            self.remove_unreferenced_images(&dead).await?;
        } else {
            self.write_segment(&snapshot, rows, &retired).await?;
        }
        report.purged_panoramas += before - self.catalog.panoramas().await?.len();
        for segment in &segments {
            for file in &segment.files {
                remove_quietly(file);
            }
        }
        report.segments_after = self.snapshot().segments().count();
        Ok(report)
    }
}

impl Gallery {
    /// Counts and sizes, from the current snapshot and the files on disk.
    pub async fn stats(&self) -> anyhow::Result<GalleryStats> {
        let snapshot = self.snapshot();
        let rows = self.catalog.panoramas().await?;
        let sealed_rows: usize = snapshot.segments().map(|s| s.data.len()).sum();
        let head_windows: usize = snapshot.head().map(|h| h.values.len() / h.dim.max(1)).sum();
        let mut bytes = DiskBytes::default();
        for entry in fs::read_dir(&self.dir)? {
            let path = entry?.path();
            let name = path.file_name().and_then(|n| n.to_str()).unwrap_or_default().to_owned();
            if name.starts_with(CATALOG) {
                bytes.catalog += tree_size(&path);
            }
        }
        for s in snapshot.segments() {
            bytes.segments += s.files.first().map(|f| tree_size(f)).unwrap_or(0);
            bytes.ann += s.files.iter().skip(1).map(|f| tree_size(f)).sum::<u64>();
        }
        bytes.images = tree_size(&self.dir.join(IMAGES));
        let windows = snapshot.live_window_count();
        Ok(GalleryStats {
            encoder: snapshot.config().encoder.0.clone(),
            windows_config: snapshot.config().windows,
            dtype: snapshot.config().dtype,
            panoramas: snapshot.panorama_count(),
            tombstones: rows.iter().filter(|p| p.state == "deleted").count(),
            windows,
            head_windows,
            sealed_rows,
            dead_rows: snapshot.segments().map(|s| s.owners.iter().filter(|o| !snapshot.is_live(o.0)).count()).sum(),
            segments: snapshot.segments().count(),
            bytes_per_window: (bytes.segments + bytes.ann) as f64 / sealed_rows.max(1) as f64,
            bytes,
        })
    }

    /// Checks everything the catalog promises against the files; returns the problems found.
    pub async fn verify(&self) -> anyhow::Result<Vec<String>> {
        let snapshot = self.snapshot();
        let mut problems = self.catalog.integrity_check().await?;
        let config = snapshot.config();
        for p in snapshot.panoramas() {
            let planned = config.windows.plan_covering(p.width, p.height, p.coverage).map(|w| w.len()).unwrap_or(0);
            if planned != p.windows.count() as usize {
                problems.push(format!("panorama {}: {} windows, the plan has {planned}", p.id, p.windows.count()));
            }
            let path = self.image_path(p);
            match crate::sha256::file(&path) {
                Ok(sha) if sha == p.image_sha256 => {}
                Ok(sha) => problems.push(format!("panorama {}: image {} has sha256 {sha}", p.id, path.display())),
                Err(err) => problems.push(format!("panorama {}: {err:#}", p.id)),
            }
        }
        for s in snapshot.segments() {
            if s.data.encoder() != &config.encoder {
                problems.push(format!("segment {}: encoder {} differs from the gallery's", s.id, s.data.encoder()));
            }
            match &s.ann {
                Some(ann) if ann.len() != s.data.len() => {
                    problems.push(format!("segment {}: graph has {} nodes for {} rows", s.id, ann.len(), s.data.len()))
                }
                None if !s.data.is_empty() => problems.push(format!("segment {}: no graph", s.id)),
                _ => {}
            }
            for (row, (panorama, _)) in s.owners.iter().enumerate() {
                if let Some(p) = snapshot.panorama(*panorama)
                    && !matches!(p.windows, WindowSpan::Segment { segment_id, .. } if segment_id == s.id)
                {
                    problems.push(format!("segment {} row {row}: owned by panorama {panorama} stored elsewhere", s.id));
                }
            }
        }
        for entry in fs::read_dir(self.dir.join(SEGMENTS))? {
            let path = entry?.path();
            if !snapshot.segments().any(|s| s.files.contains(&path)) {
                problems
                    .push(format!("{} is not in the catalog (a crash leftover; a writer sweeps it)", path.display()));
            }
        }
        Ok(problems)
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct GalleryStats {
    pub encoder: String,
    pub windows_config: crate::windows::WindowConfig,
    pub dtype: Dtype,
    pub panoramas: usize,
    pub tombstones: usize,
    /// Windows of live panoramas.
    pub windows: usize,
    pub head_windows: usize,
    pub sealed_rows: usize,
    /// Sealed rows of tombstoned panoramas, reclaimed by compaction.
    pub dead_rows: usize,
    pub segments: usize,
    pub bytes: DiskBytes,
    /// Segment plus graph bytes on disk per sealed row.
    pub bytes_per_window: f64,
}

#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct DiskBytes {
    pub catalog: u64,
    pub segments: u64,
    pub ann: u64,
    pub images: u64,
}

fn tree_size(path: &Path) -> u64 {
    match fs::metadata(path) {
        Ok(m) if m.is_dir() => fs::read_dir(path)
            .map(|entries| entries.filter_map(|e| e.ok()).map(|e| tree_size(&e.path())).sum())
            .unwrap_or(0),
        Ok(m) => m.len(),
        Err(_) => 0,
    }
}

/// What compaction did.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct CompactReport {
    pub segments_before: usize,
    pub segments_after: usize,
    pub dead_rows: usize,
    pub purged_panoramas: usize,
}

/// What `add` checks before it stores anything: windows and descriptors that match the gallery.
fn check_panorama(panorama: &IndexedPanorama<'_>, config: &GalleryConfig, dim: Option<usize>) -> anyhow::Result<()> {
    let dim = dim.or_else(|| panorama.descriptors.first().map(Vec::len)).unwrap_or(0);
    ensure!(
        panorama.windows.len() == panorama.descriptors.len(),
        "{} windows but {} descriptors",
        panorama.windows.len(),
        panorama.descriptors.len()
    );
    ensure!(!panorama.windows.is_empty(), "a panorama needs at least one window");
    let planned = config.windows.plan_covering(panorama.width, panorama.height, panorama.meta.coverage)?;
    ensure!(planned.as_slice() == panorama.windows, "windows do not follow the gallery's window plan");
    if let Some((lat, lon)) = panorama.meta.position {
        ensure!((-90.0..=90.0).contains(&lat) && (-180.0..=180.0).contains(&lon), "lat/lon out of range");
    }
    for d in panorama.descriptors {
        ensure!(d.len() == dim, "descriptor of {} values; the gallery's are {dim}", d.len());
        ensure!(d.iter().all(|v| v.is_finite()), "descriptor has non-finite values");
    }
    Ok(())
}

async fn read_config(catalog: &Catalog) -> anyhow::Result<GalleryConfig> {
    let get = |key: &'static str| async move {
        catalog.meta(key).await?.with_context(|| format!("the gallery catalog has no {key} setting"))
    };
    Ok(GalleryConfig {
        encoder: EncoderId(get("encoder").await?),
        windows: serde_json::from_str(&get("windows").await?).context("gallery window settings")?,
        dtype: serde_json::from_str(&get("dtype").await?).context("gallery dtype")?,
    })
}

fn record_from_row(row: &PanoramaRow, windows: WindowSpan) -> anyhow::Result<PanoramaRecord> {
    Ok(PanoramaRecord {
        id: row.id,
        external_id: row.external_id.clone(),
        position: row.lat.zip(row.lon),
        heading_deg: row.heading_deg,
        captured_at: row.captured_at.clone(),
        width: u32::try_from(row.width)?,
        height: u32::try_from(row.height)?,
        image_sha256: row.image_sha256.clone(),
        image_path: row.image_path.clone(),
        coverage: match (row.h_coverage_deg, row.v_coverage_deg) {
            (Some(h), Some(v)) => Some(crate::windows::Coverage::new(h, v)?),
            (None, None) => None,
            _ => bail!("panorama {} has half a coverage", row.id),
        },
        created_at: row.created_at.clone(),
        updated_at: row.updated_at.clone(),
        windows,
    })
}

/// Builds the in-memory view from the catalog: live panoramas, their rows, segments and graphs.
async fn load_snapshot(dir: &Path, catalog: &Catalog, config: Arc<GalleryConfig>) -> anyhow::Result<Snapshot> {
    let mut segments = BTreeMap::new();
    for s in catalog.segments().await? {
        let data = Segment::open(&dir.join(&s.file))?;
        EncoderId(config.encoder.0.clone()).ensure_same(data.encoder())?;
        ensure!(
            data.len() as i64 == s.row_count,
            "segment {} has {} rows, catalog says {}",
            s.file,
            data.len(),
            s.row_count
        );
        let ann = match &s.ann_dir {
            Some(ann_dir) => {
                let ann = AnnIndex::load(&dir.join(ann_dir))?;
                ensure!(ann.len() == data.len(), "graph {ann_dir} has {} nodes for {} rows", ann.len(), data.len());
                Some(ann)
            }
            None => None,
        };
        let owners = vec![(-1, 0); data.len()];
        let files = std::iter::once(dir.join(&s.file)).chain(s.ann_dir.as_ref().map(|a| dir.join(a))).collect();
        segments.insert(s.id, SealedSegment { id: s.id, data, ann, owners, files });
    }
    let mut spans: BTreeMap<i64, WindowSpan> = BTreeMap::new();
    let mut head: BTreeMap<i64, HeadEntry> = BTreeMap::new();
    for w in catalog.live_windows().await? {
        match w.location {
            WindowLocation::Segment { segment_id, row } => {
                let segment = segments.get_mut(&segment_id).context("window in an unknown segment")?;
                let slot = segment.owners.get_mut(row as usize).context("window row beyond its segment")?;
                *slot = (w.panorama_id, w.window_index);
                let span =
                    spans.entry(w.panorama_id).or_insert(WindowSpan::Segment { segment_id, first_row: row, count: 0 });
                match span {
                    WindowSpan::Segment { segment_id: s, first_row, count }
                        if *s == segment_id && *first_row + *count == row =>
                    {
                        *count += 1
                    }
                    _ => bail!("windows of panorama {} are not contiguous in one segment", w.panorama_id),
                }
            }
            WindowLocation::Head { descriptor } => {
                let span = spans.entry(w.panorama_id).or_insert(WindowSpan::Head { count: 0 });
                match span {
                    WindowSpan::Head { count } => *count += 1,
                    _ => bail!("panorama {} has windows both sealed and in the head", w.panorama_id),
                }
                let entry = head.entry(w.panorama_id).or_insert(HeadEntry {
                    panorama_id: w.panorama_id,
                    dim: descriptor.len(),
                    values: Vec::new(),
                });
                ensure!(
                    entry.dim == descriptor.len(),
                    "head descriptors of panorama {} differ in length",
                    w.panorama_id
                );
                entry.values.extend_from_slice(&descriptor);
            }
        }
    }
    let mut panoramas = imbl::OrdMap::new();
    for row in catalog.panoramas().await? {
        if row.state != "ready" {
            continue;
        }
        let span = spans.remove(&row.id).with_context(|| format!("panorama {} has no windows", row.id))?;
        panoramas.insert(row.id, Arc::new(record_from_row(&row, span)?));
    }
    Ok(Snapshot {
        config,
        panoramas,
        segments: segments.into_iter().map(|(id, s)| (id, Arc::new(s))).collect(),
        head: head.into_iter().map(|(id, e)| (id, Arc::new(e))).collect(),
    })
}

/// Removes files under `segments/` and `images/` that the catalog does not name: the leftovers of
/// a crash between writing a file and committing the transaction that names it.
async fn sweep_leftovers(dir: &Path, catalog: &Catalog) -> anyhow::Result<()> {
    let mut known: HashSet<PathBuf> = HashSet::new();
    for s in catalog.segments().await? {
        known.insert(dir.join(&s.file));
        if let Some(ann) = &s.ann_dir {
            known.insert(dir.join(ann));
        }
    }
    for p in catalog.panoramas().await? {
        known.insert(dir.join(&p.image_path));
    }
    for image_path in jobs::queued_images(catalog).await? {
        known.insert(dir.join(image_path));
    }
    let mut removed = 0;
    for entry in fs::read_dir(dir.join(SEGMENTS))? {
        let path = entry?.path();
        if !known.contains(&path) {
            remove_quietly(&path);
            removed += 1;
        }
    }
    for shard in fs::read_dir(dir.join(IMAGES))? {
        let shard = shard?.path();
        if !shard.is_dir() {
            continue;
        }
        for entry in fs::read_dir(&shard)? {
            let path = entry?.path();
            if !known.contains(&path) {
                remove_quietly(&path);
                removed += 1;
            }
        }
    }
    if removed > 0 {
        tracing::warn!(removed, gallery = %dir.display(), "removed files left by an interrupted write");
    }
    Ok(())
}

/// Removes a segment and its graph that no catalog row names, with their `.part` files.
fn remove_segment_files(files: &[PathBuf]) {
    for file in files {
        remove_quietly(file);
        remove_quietly(&durable::part_path(file));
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
