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
use super::catalog::{Catalog, PanoramaRow, SegmentRow, WindowLocation};
use super::live::LivePanoramas;
use super::segment::Segment;
use super::snapshot::{GalleryConfig, Head, HeadEntry, PanoramaRecord, SealedSegment, Snapshot, WindowSpan};
use super::{Access, CATALOG, DEFAULT_SEAL_THRESHOLD, Gallery, IMAGES, LOCK, SEGMENTS, TABLES, remove_quietly};
use crate::encoder::tables::{carry_into, install_carried};
use crate::encoder::{EncoderConfig, EncoderId};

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
        sync_tables(dir, &config, access);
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

impl Gallery {
    /// The settings the gallery in `dir` was created with, read from its catalog alone (no segment
    /// or graph is loaded): what `index --reduce` checks before it opens the gallery to write.
    pub async fn stored_config(dir: &Path) -> anyhow::Result<GalleryConfig> {
        let catalog = super::repair::open_catalog(dir, false).await?;
        let config = read_config(&catalog).await;
        catalog.close().await;
        config
    }
}

/// Keeps the gallery's copy of its encoder's tables (`encoder::tables`): a writer copies in any the
/// home has and the gallery lacks (galleries made before they carried tables get them here), and
/// every opener installs into the home what the gallery carries. Neither stops the open: a table
/// that is still missing fails later, where the encoder is loaded, with what to do about it.
fn sync_tables(dir: &Path, config: &GalleryConfig, access: Access) {
    let tables = dir.join(TABLES);
    if access == Access::Write {
        let carried = EncoderConfig::from_id(&config.encoder).and_then(|encoder| carry_into(&tables, &encoder));
        if let Err(err) = carried {
            tracing::warn!(gallery = %dir.display(), error = %format!("{err:#}"), "could not copy its tables into the gallery");
        }
    }
    match install_carried(&tables) {
        Ok(0) => {}
        Ok(installed) => tracing::info!(installed, gallery = %dir.display(), "installed the gallery's tables"),
        Err(err) => {
            tracing::warn!(gallery = %dir.display(), error = %format!("{err:#}"), "could not install its tables")
        }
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
    // The checksums (a blocking thread) run beside the catalog read (this task); at 10^6 windows each
    // segment's took about a second with BLAKE3. They check the segments listed just before; one the
    // state read then names differently (a writer sealed or merged in between) is checked after it.
    let is_open = |s: &SegmentRow| {
        let files = segment_files(dir, s);
        previous.and_then(|p| p.segments.get(&s.id)).filter(|o| {
            o.files == files && s.file_sha256.is_some() && o.checksums == (s.file_sha256.clone(), s.ann_sha256.clone())
        })
    };
    let listed: Vec<SegmentRow> = catalog.segments().await?.into_iter().filter(|s| is_open(s).is_none()).collect();
    let checking = open_segments(dir, &config.encoder, listed);
    let (state, mut checked) = tokio::try_join!(catalog.read_state(), checking)?;
    let mut segments = BTreeMap::new();
    let mut late = Vec::new();
    for s in state.segments {
        if let Some(open) = is_open(&s) {
            segments.insert(s.id, unowned_segment(dir, &s, Arc::clone(&open.data), open.ann.clone()));
            continue;
        }
        match checked.iter().position(|(listed, _)| listed == &s) {
            Some(i) => {
                let (data, ann) = checked.swap_remove(i).1.map_err(|d| d.error(dir))?;
                segments.insert(s.id, unowned_segment(dir, &s, Arc::new(data), ann.map(Arc::new)));
            }
            None => late.push(s),
        }
    }
    for (s, result) in open_segments(dir, &config.encoder, late).await? {
        let (data, ann) = result.map_err(|d| d.error(dir))?;
        segments.insert(s.id, unowned_segment(dir, &s, Arc::new(data), ann.map(Arc::new)));
    }
    let read = started.elapsed();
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
        catalog_and_checksums_ms = read.as_millis(),
        built_from_rows_ms = (started.elapsed() - read).as_millis(),
        "snapshot loaded"
    );
    let snapshot = Snapshot {
        config,
        panoramas,
        segments: segments.into_iter().map(|(id, s)| (id, Arc::new(s))).collect(),
        head: Head { entries: head.into_iter().map(|(id, e)| (id, Arc::new(e))).collect() },
        local: super::local::LocalFiles::open(dir)?.map(Arc::new),
    };
    Ok((snapshot, state.data_version))
}

/// A segment's file and graph directory, as a snapshot keeps them.
fn segment_files(dir: &Path, s: &SegmentRow) -> Vec<PathBuf> {
    std::iter::once(dir.join(&s.file)).chain(s.ann_dir.as_ref().map(|a| dir.join(a))).collect()
}

/// A checked and loaded segment, or why it cannot be used.
type Checked = Result<(Segment, Option<AnnIndex>), super::repair::SegmentDamage>;

/// Checks and loads `rows`' segments on a blocking thread, so no async worker waits on a disk.
/// One at a time: in the one run that opened two at once (BLAKE3 on both cores), each took
/// 1.6-2x as long and the whole was no faster (BENCHMARKS, issue 15).
async fn open_segments(
    dir: &Path,
    encoder: &EncoderId,
    rows: Vec<SegmentRow>,
) -> anyhow::Result<Vec<(SegmentRow, Checked)>> {
    if rows.is_empty() {
        return Ok(Vec::new());
    }
    let (dir, encoder) = (dir.to_path_buf(), encoder.clone());
    tokio::task::spawn_blocking(move || {
        rows.into_iter()
            .map(|s| {
                let checked = super::repair::check_segment(&dir, &s, &encoder);
                (s, checked)
            })
            .collect()
    })
    .await
    .context("the segment-opening thread panicked")
}

/// The catalog row `row`'s segment, opened as `data` and `ann`, with its files and checksums as
/// the row names them; the catalog's panorama rows fill in its rows' owners next.
fn unowned_segment(dir: &Path, row: &SegmentRow, data: Arc<Segment>, ann: Option<Arc<AnnIndex>>) -> SealedSegment {
    let owners = vec![(-1, 0); data.len()];
    let checksums = (row.file_sha256.clone(), row.ann_sha256.clone());
    SealedSegment { id: row.id, data, ann, owners, files: segment_files(dir, row), checksums }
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::synthetic::{self, ClusteredVectors};
    use crate::gallery::catalog::PanoramaMeta;
    use crate::gallery::{Dtype, IndexedPanorama};
    use crate::windows::Coverage;

    /// The snapshot's panoramas are read through rusqlite in one join (`Catalog::read_state`);
    /// each must equal its row as sqlx reads it, every f64 bit for bit and every text as stored,
    /// sealed or in the head, and a tombstone must be left out.
    #[tokio::test]
    async fn a_reopened_snapshot_holds_each_live_panorama_exactly_as_its_catalog_row() {
        let dir = tempfile::tempdir().unwrap();
        let config = synthetic::gallery_config(16, Dtype::F32);
        let mut gallery = Gallery::open(dir.path(), Access::Write, Some(&config)).await.unwrap();
        gallery.set_seal_threshold(usize::MAX);
        let mut vectors = ClusteredVectors::new(5, 16, 4);
        let (mut ids, mut window_counts) = (Vec::new(), BTreeMap::new());
        for p in 0..24u32 {
            // Coordinates with all 53 bits of mantissa in use, which 15 significant digits lose.
            let lat = (f64::from(p) * 0.731_058_578_630_004_9).sin() * 89.999_999_999_999_97;
            let lon = (f64::from(p) * 1.618_033_988_749_895).cos() * 179.999_999_999_999_94;
            let meta = PanoramaMeta {
                external_id: (p % 5 != 0).then(|| format!("pano \"{p}\", é ✓ \n'x'")),
                position: (p % 7 != 3).then_some((lat, lon)),
                heading_deg: (p % 4 != 1).then_some(f64::from(p) * 14.999_999_999_999_998 + 0.1),
                captured_at: (p % 3 == 0).then(|| format!("2019-05-{:02}T10:00:00.123456Z", p + 1)),
                coverage: (p % 6 == 2).then(|| Coverage::new(180.000_000_000_000_03, 90.000_000_000_000_01).unwrap()),
            };
            let bytes = u64::from(p).to_le_bytes();
            let plan = config.windows.plan_covering(2 * (1000 + p), 1000 + p, meta.coverage).unwrap();
            let descriptors = vectors.panorama(plan.len());
            let outcome = gallery
                .add(IndexedPanorama {
                    meta,
                    width: 2 * (1000 + p),
                    height: 1000 + p,
                    image_bytes: &bytes,
                    image_extension: "bin",
                    image_sha256: crate::sha256::hex(&bytes[..]).unwrap(),
                    windows: &plan,
                    descriptors: &descriptors,
                    reserved_id: None,
                    local_features: None,
                })
                .await
                .unwrap();
            ids.push(outcome.panorama_id());
            window_counts.insert(outcome.panorama_id(), plan.len());
            if p == 15 {
                gallery.seal().await.unwrap().unwrap();
            }
        }
        let (sealed_gone, head_gone) = (ids[4], ids[20]);
        assert!(gallery.delete(sealed_gone).await.unwrap() && gallery.delete(head_gone).await.unwrap());
        gallery.close().await;

        let reopened = Gallery::open(dir.path(), Access::ReadOnly, None).await.unwrap();
        let snapshot = reopened.snapshot();
        let rows = reopened.catalog.panoramas().await.unwrap();
        assert_eq!(rows.len(), 24);
        let mut sealed = 0;
        for row in rows {
            let Some(record) = snapshot.panorama(row.id) else {
                assert!(row.state == "deleted" && [sealed_gone, head_gone].contains(&row.id), "{row:?} is missing");
                continue;
            };
            assert_ne!(row.id, sealed_gone);
            assert_eq!(**record, record_from_row(&row, record.windows).unwrap());
            let bits = |p: Option<(f64, f64)>| p.map(|(a, b)| (a.to_bits(), b.to_bits()));
            assert_eq!(bits(record.position), bits(row.lat.zip(row.lon)));
            assert_eq!(record.heading_deg.map(f64::to_bits), row.heading_deg.map(f64::to_bits));
            match record.windows {
                WindowSpan::Segment { count, .. } => {
                    sealed += 1;
                    assert_eq!(count as usize, window_counts[&row.id]);
                }
                WindowSpan::Head { count } => assert_eq!(count as usize, window_counts[&row.id]),
                other => panic!("an embedded gallery's panorama has {other:?}"),
            }
        }
        assert_eq!((sealed, snapshot.panorama_count()), (15, 22), "16 sealed and 8 in the head, one of each deleted");
    }
}
