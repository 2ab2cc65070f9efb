//! Opening a gallery and recovering from a crash: the build settings, the snapshot loaded from the
//! catalog, and the sweep of files no catalog row names.

use std::collections::{BTreeMap, HashSet};
use std::fs::{self, File};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, bail, ensure};
use arc_swap::ArcSwap;
use tokio::sync::Mutex;

use super::ann::{AnnIndex, AnnParams};
use super::catalog::{Catalog, PanoramaRow, WindowLocation};
use super::live::LivePanoramas;
use super::segment::Segment;
use super::snapshot::{GalleryConfig, Head, HeadEntry, PanoramaRecord, SealedSegment, Snapshot, WindowSpan};
use super::{Access, CATALOG, DEFAULT_SEAL_THRESHOLD, Gallery, IMAGES, LOCK, SEGMENTS, remove_quietly};
use crate::encoder::EncoderId;

impl Gallery {
    /// For a read-only gallery beside a writer: loads what the writer has committed since this view
    /// was read, if anything; true when the snapshot changed. Segments already open are shared, so
    /// a refresh reads the catalog and only the segments sealed or merged since. On an error (a
    /// segment retired while it was being opened) the current view stays; call again later.
    pub async fn refresh(&self) -> anyhow::Result<bool> {
        use std::sync::atomic::Ordering;
        // A writer's own snapshot is the catalog's state already.
        if self.access == Access::Write
            || self.catalog.data_version().await? == self.seen_data_version.load(Ordering::Acquire)
        {
            return Ok(false);
        }
        let current = self.snapshot();
        let (next, data_version) =
            load_snapshot(&self.dir, &self.catalog, Arc::clone(&current.config), Some(&current)).await?;
        self.current.store(Arc::new(next));
        self.seen_data_version.store(data_version, Ordering::Release);
        Ok(true)
    }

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
                    let path = dir.join(sub);
                    fs::create_dir_all(&path).map_err(|e| super::preflight::denied(&path, "creating", e))?;
                }
                Some(take_lock(dir)?)
            }
            Access::ReadOnly => None,
        };
        let catalog = super::repair::open_catalog(dir, access == Access::Write).await?;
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
            super::repair::record_missing_checksums(dir, &catalog).await?;
        }
        let (snapshot, data_version) =
            load_snapshot(dir, &catalog, Arc::new(config), None).await.map_err(|e| damaged_catalog(dir, e))?;
        Ok(Self {
            dir: dir.to_path_buf(),
            catalog,
            current: ArcSwap::from_pointee(snapshot),
            access,
            write_lock: Mutex::new(()),
            seal_lock: Mutex::new(()),
            ann_params: AnnParams::default(),
            seal_threshold: DEFAULT_SEAL_THRESHOLD,
            merge_policy: Default::default(),
            seen_data_version: std::sync::atomic::AtomicI64::new(data_version),
            _lock_file: lock_file,
        })
    }
}

pub(super) async fn read_config(catalog: &Catalog) -> anyhow::Result<GalleryConfig> {
    let get = |key: &'static str| async move {
        catalog.meta(key).await?.with_context(|| format!("the gallery catalog has no {key} setting"))
    };
    Ok(GalleryConfig {
        encoder: EncoderId(get("encoder").await?),
        windows: serde_json::from_str(&get("windows").await?).context("gallery window settings")?,
        dtype: serde_json::from_str(&get("dtype").await?).context("gallery dtype")?,
    })
}

pub(super) fn record_from_row(row: &PanoramaRow, windows: WindowSpan) -> anyhow::Result<PanoramaRecord> {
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

/// A catalog whose rows contradict each other or its files (a window beyond its segment's rows, a
/// panorama without windows) is damaged too; a [`super::repair::Damaged`] error passes unchanged.
fn damaged_catalog(dir: &Path, err: anyhow::Error) -> anyhow::Error {
    if err.chain().any(|c| c.downcast_ref::<super::repair::Damaged>().is_some())
        || !(err.chain().any(|c| c.downcast_ref::<Inconsistent>().is_some())
            || super::repair::is_corrupt_database(&err))
    {
        return err;
    }
    super::repair::Damaged::new(dir, CATALOG, format!("{err:#}")).into()
}

/// The catalog contradicts itself.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
struct Inconsistent(String);

/// Builds the in-memory view from the catalog: live panoramas, their rows, segments and graphs.
/// Segments that `previous` already has open (same id, files and checksums) are shared, not
/// checked and loaded again. Returns the catalog's `data_version` the view was read at.
pub(super) async fn load_snapshot(
    dir: &Path,
    catalog: &Catalog,
    config: Arc<GalleryConfig>,
    previous: Option<&Snapshot>,
) -> anyhow::Result<(Snapshot, i64)> {
    let started = std::time::Instant::now();
    let state = catalog.read_state().await?;
    let mut segments = BTreeMap::new();
    let mut to_open = Vec::new();
    for s in state.segments {
        let files: Vec<PathBuf> =
            std::iter::once(dir.join(&s.file)).chain(s.ann_dir.as_ref().map(|a| dir.join(a))).collect();
        let checksums = (s.file_sha256.clone(), s.ann_sha256.clone());
        let open = previous
            .and_then(|p| p.segments.get(&s.id))
            .filter(|o| o.files == files && checksums.0.is_some() && o.checksums == checksums);
        match open {
            Some(open) => {
                let segment = unowned_segment(s.id, Arc::clone(&open.data), open.ann.clone(), files, checksums);
                segments.insert(s.id, segment);
            }
            None => to_open.push((s, files, checksums)),
        }
    }
    // The checksums are most of an open (10^6 windows: 1 s a segment from the page cache, up to 9 s
    // from disk), so they hold no async worker. One segment at a time: in the one run that opened
    // two at once, each took 1.6-2x as long and the whole was no faster (BENCHMARKS, issue 15).
    let opened = {
        let (dir, encoder) = (dir.to_path_buf(), config.encoder.clone());
        tokio::task::spawn_blocking(move || {
            let opened: Vec<_> = to_open
                .iter()
                .map(|(s, _, _)| super::repair::check_segment(&dir, s, &encoder).map_err(|d| d.error(&dir)))
                .collect();
            (to_open, opened)
        })
        .await
        .context("the segment-opening thread panicked")?
    };
    for ((s, files, checksums), result) in opened.0.into_iter().zip(opened.1) {
        let (data, ann) = result?;
        segments.insert(s.id, unowned_segment(s.id, Arc::new(data), ann.map(Arc::new), files, checksums));
    }
    let segments_opened = started.elapsed();
    let mut spans: BTreeMap<i64, WindowSpan> = BTreeMap::new();
    let mut head: BTreeMap<i64, HeadEntry> = BTreeMap::new();
    for range in state.sealed {
        let (panorama_id, segment_id, first_row) = (range.panorama_id, range.segment_id, range.first_row);
        let segment = segments.get_mut(&segment_id).ok_or_else(|| {
            Inconsistent(format!("the windows of panorama {panorama_id} are in unknown segment {segment_id}"))
        })?;
        let rows = first_row as usize..first_row as usize + range.windows.len();
        let slots = segment.owners.get_mut(rows).ok_or_else(|| {
            Inconsistent(format!("the windows of panorama {panorama_id} run beyond segment {segment_id}'s rows"))
        })?;
        for (slot, w) in slots.iter_mut().zip(&range.windows) {
            *slot = (panorama_id, w.0);
        }
        spans.insert(panorama_id, WindowSpan::Segment { segment_id, first_row, count: range.windows.len() as u32 });
    }
    for w in state.windows {
        match w.location {
            WindowLocation::Segment { segment_id, row } => {
                let segment = segments.get_mut(&segment_id).ok_or_else(|| {
                    Inconsistent(format!("a window of panorama {} is in unknown segment {segment_id}", w.panorama_id))
                })?;
                let slot = segment.owners.get_mut(row as usize).ok_or_else(|| {
                    Inconsistent(format!(
                        "a window of panorama {} is beyond segment {segment_id}'s rows",
                        w.panorama_id
                    ))
                })?;
                *slot = (w.panorama_id, w.window_index);
                let span =
                    spans.entry(w.panorama_id).or_insert(WindowSpan::Segment { segment_id, first_row: row, count: 0 });
                match span {
                    WindowSpan::Segment { segment_id: s, first_row, count }
                        if *s == segment_id && *first_row + *count == row =>
                    {
                        *count += 1
                    }
                    _ => {
                        return Err(Inconsistent(format!(
                            "windows of panorama {} are not contiguous in one segment",
                            w.panorama_id
                        ))
                        .into());
                    }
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
    let mut panoramas = LivePanoramas::default();
    for row in state.panoramas {
        if row.state != "ready" {
            continue;
        }
        let span = spans.remove(&row.id).ok_or_else(|| Inconsistent(format!("panorama {} has no windows", row.id)))?;
        panoramas.insert(Arc::new(record_from_row(&row, span)?));
    }
    tracing::debug!(
        segments_ms = segments_opened.as_millis(),
        catalog_rows_ms = (started.elapsed() - segments_opened).as_millis(),
        "snapshot loaded"
    );
    let snapshot = Snapshot {
        config,
        panoramas,
        segments: segments.into_iter().map(|(id, s)| (id, Arc::new(s))).collect(),
        head: Head { entries: head.into_iter().map(|(id, e)| (id, Arc::new(e))).collect() },
    };
    Ok((snapshot, state.data_version))
}

/// A segment whose rows' owners the catalog's rows fill in next.
fn unowned_segment(
    id: i64,
    data: Arc<Segment>,
    ann: Option<Arc<AnnIndex>>,
    files: Vec<PathBuf>,
    checksums: (Option<String>, Option<String>),
) -> SealedSegment {
    let owners = vec![(-1, 0); data.len()];
    SealedSegment { id, data, ann, owners, files, checksums }
}

/// Removes files under `segments/` and `images/` that the catalog does not name: the leftovers of
/// a crash between writing a file and committing the transaction that names it.
async fn sweep_leftovers(dir: &Path, catalog: &Catalog) -> anyhow::Result<()> {
    let unnamed = unnamed_files(dir, catalog).await?;
    let removed = unnamed.segments.len() + unnamed.images.len();
    for path in unnamed.segments.iter().chain(&unnamed.images) {
        remove_quietly(path);
    }
    if removed > 0 {
        tracing::warn!(removed, gallery = %dir.display(), "removed files left by an interrupted write");
    }
    Ok(())
}

/// The files under `segments/` and under `images/`' shards that no catalog row names.
pub(super) struct UnnamedFiles {
    pub segments: Vec<PathBuf>,
    pub images: Vec<PathBuf>,
}

pub(super) async fn unnamed_files(dir: &Path, catalog: &Catalog) -> anyhow::Result<UnnamedFiles> {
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
    for image_path in catalog.queued_images().await? {
        known.insert(dir.join(image_path));
    }
    let mut unnamed = UnnamedFiles { segments: Vec::new(), images: Vec::new() };
    for entry in fs::read_dir(dir.join(SEGMENTS))? {
        let path = entry?.path();
        if !known.contains(&path) {
            unnamed.segments.push(path);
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
                unnamed.images.push(path);
            }
        }
    }
    Ok(unnamed)
}

/// The gallery's exclusive write lock, held for as long as the file stays open.
pub(super) fn take_lock(dir: &Path) -> anyhow::Result<File> {
    let lock = dir.join(LOCK);
    let file = File::options()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&lock)
        .map_err(|e| super::preflight::denied(&lock, "writing", e))?;
    if file.try_lock().is_err() {
        bail!("gallery {} is open for writing by another process", dir.display());
    }
    Ok(file)
}
