//! Damage found at start-up, and its repair.
//!
//! Every segment and graph is checked against the checksum its catalog row recorded before any parser
//! reads it (hnsw_rs's loader, which dumps sealed before the flat graph still go through, trusts
//! its input: a flipped length is a panic, an exit or an out-of-bounds read), and the catalog gets
//! SQLite's `quick_check`. Damage is a [`Damaged`]
//! error that names the file and the repair; nothing is served from a damaged gallery.
//!
//! [`Gallery::repair`] rebuilds what is damaged from what is intact: a graph from its segment's
//! rows, a segment's panoramas from their stored images (re-encoded by the caller, since the
//! gallery never runs a network) into the head and then a new seal, and a catalog by copying every
//! row SQLite can still read into a fresh one. Each step is one transaction or one atomic rename,
//! so a repair that is interrupted is simply run again.

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail, ensure};
use serde::Serialize;

use super::ann::{AnnIndex, AnnParams};
use super::catalog::{Catalog, SegmentRow, WindowLocation};
use super::segment::Segment;
use super::snapshot::GalleryConfig;
use super::{Access, CATALOG, Gallery, IMAGES, WINDOW_ENCODING, remove_quietly};
use crate::encoder::EncoderId;
use crate::windows::{Coverage, Window};

/// A file of the gallery is damaged: the gallery is refused until it is repaired.
#[derive(Debug, thiserror::Error)]
#[error(
    "gallery {dir}: {file} is damaged ({what}); it is not served until repaired: run `panoloc gallery verify \
     --repair --gallery {dir}` (it rebuilds graphs from their segments, segments from the stored panoramas, \
     and the catalog from what SQLite can still read)"
)]
pub struct Damaged {
    pub dir: String,
    /// Relative to the gallery directory.
    pub file: String,
    pub what: String,
}

impl Damaged {
    pub(super) fn new(dir: &Path, file: impl Into<String>, what: impl Into<String>) -> Self {
        Self { dir: dir.display().to_string(), file: file.into(), what: what.into() }
    }
}

/// Why a segment cannot be used as it is.
pub(super) enum SegmentDamage {
    /// The rows themselves: the panoramas must be re-encoded.
    Data { file: String, what: String },
    /// Only the graph: it can be rebuilt from the (intact) rows.
    Graph { data: Segment, file: String, what: String },
}

impl SegmentDamage {
    pub(super) fn error(self, dir: &Path) -> anyhow::Error {
        match self {
            Self::Data { file, what } | Self::Graph { file, what, .. } => Damaged::new(dir, file, what).into(),
        }
    }
}

/// Checks a segment and its graph against their catalog row and loads them. The checksums are
/// checked first, so a damaged file never reaches a parser.
pub(super) fn check_segment(
    dir: &Path,
    s: &SegmentRow,
    encoder: &EncoderId,
) -> Result<(Segment, Option<AnnIndex>), SegmentDamage> {
    let data_damage = |what: String| SegmentDamage::Data { file: s.file.clone(), what };
    let path = dir.join(&s.file);
    let started = std::time::Instant::now();
    if let Some(want) = &s.file_sha256 {
        match super::checksum::of_file_as(&path, want) {
            Ok(got) if &got == want => {}
            Ok(got) => return Err(data_damage(format!("checksum {got}, the catalog recorded {want}"))),
            Err(err) => return Err(data_damage(format!("{err:#}"))),
        }
    }
    let data = Segment::open(&path).map_err(|e| data_damage(format!("{e:#}")))?;
    if let Err(err) = encoder.ensure_same(data.encoder()) {
        return Err(data_damage(format!("{err:#}")));
    }
    if data.len() as i64 != s.row_count {
        return Err(data_damage(format!("{} rows, the catalog says {}", data.len(), s.row_count)));
    }
    let Some(ann_dir) = &s.ann_dir else { return Ok((data, None)) };
    let ann_path = dir.join(ann_dir);
    let graph = (|| {
        let Some(want) = &s.ann_sha256 else {
            // No checksum (sealed before they were kept): hnsw_rs's loader must not read an
            // unverified dump, so the graph is built again from the rows, in memory.
            return rows_graph(&data).map_err(|e| format!("{e:#}"));
        };
        let got = AnnIndex::checksum_as(&ann_path, want).map_err(|e| format!("{e:#}"))?;
        if &got != want {
            return Err(format!("checksum {got}, the catalog recorded {want}"));
        }
        let checked = started.elapsed();
        let ann = AnnIndex::load(&ann_path).map_err(|e| format!("{e:#}"))?;
        tracing::debug!(
            segment = %s.file,
            checksums_ms = checked.as_millis(),
            graph_load_ms = (started.elapsed() - checked).as_millis(),
            "segment opened"
        );
        ann.check_fits(&data).map_err(|e| format!("{e:#}"))?;
        Ok(ann)
    })();
    match graph {
        Ok(ann) => Ok((data, Some(ann))),
        Err(what) => Err(SegmentDamage::Graph { data, file: ann_dir.clone(), what }),
    }
}

/// Whether an error is SQLite finding its file damaged (SQLITE_CORRUPT, SQLITE_NOTADB).
pub(super) fn is_corrupt_database(err: &anyhow::Error) -> bool {
    err.chain().any(|cause| {
        cause.downcast_ref::<sqlx::Error>().and_then(|e| e.as_database_error()).is_some_and(|d| {
            let code = d.code().unwrap_or_default();
            // Extended codes keep the primary code in the low byte.
            let primary = code.parse::<i64>().map(|c| c & 0xff).unwrap_or(-1);
            primary == 11 || primary == 26 || d.message().contains("malformed")
        })
    })
}

/// Opens the catalog, refusing a damaged one with a [`Damaged`] error.
pub(super) async fn open_catalog(dir: &Path, writable: bool) -> anyhow::Result<Catalog> {
    let path = dir.join(CATALOG);
    let damaged = |err: anyhow::Error| -> anyhow::Error {
        if is_corrupt_database(&err) { Damaged::new(dir, CATALOG, format!("{err:#}")).into() } else { err }
    };
    let started = std::time::Instant::now();
    let catalog = Catalog::open(&path, writable).await.map_err(damaged)?;
    let problems = catalog.quick_check().await.map_err(damaged)?;
    tracing::debug!(open_and_check_ms = started.elapsed().as_millis(), "catalog opened");
    if !problems.is_empty() {
        let shown: Vec<&str> = problems.iter().take(3).map(String::as_str).collect();
        bail!(Damaged::new(dir, CATALOG, format!("SQLite's quick_check: {}", shown.join("; "))));
    }
    Ok(catalog)
}

/// A graph over a segment's rows, built in memory.
fn rows_graph(data: &Segment) -> anyhow::Result<AnnIndex> {
    let rows: Vec<Vec<f32>> = (0..data.len()).map(|r| data.row(r)).collect();
    let refs: Vec<&[f32]> = rows.iter().map(Vec::as_slice).collect();
    AnnIndex::build(&refs, AnnParams::default())
}

/// For segments sealed before checksums were kept: checks the file's structure, rebuilds its graph
/// from the rows (an unverified dump is never loaded) and records both checksums, so from now on
/// any change to them is found. A writer runs this before loading the snapshot.
pub(super) async fn record_missing_checksums(dir: &Path, catalog: &Catalog) -> anyhow::Result<()> {
    for s in catalog.segments().await? {
        if s.file_sha256.is_some() && (s.ann_dir.is_none() || s.ann_sha256.is_some()) {
            continue;
        }
        let data = Segment::open(&dir.join(&s.file)).map_err(|e| Damaged::new(dir, &s.file, format!("{e:#}")))?;
        if s.ann_dir.is_some() {
            rebuild_graph(dir, catalog, &s, &data).await?;
        } else {
            catalog.set_segment_checksums(s.id, &super::checksum::of_file(&dir.join(&s.file))?, None).await?;
        }
        tracing::info!(segment = %s.file, "recorded the checksums of a segment sealed before they were kept");
    }
    Ok(())
}

/// One panorama that repair needs re-encoded from its stored image.
pub struct Reencode<'a> {
    pub panorama_id: i64,
    pub image: &'a Path,
    pub width: u32,
    pub height: u32,
    pub coverage: Option<Coverage>,
    pub config: &'a GalleryConfig,
    /// How the gallery's windows were encoded (`shared-map` or `per-window`), when recorded.
    pub window_encoding: Option<&'a str>,
}

/// The windows (the gallery's plan) and one descriptor each, for a panorama to re-encode.
pub type Encoded = (Vec<Window>, Vec<Vec<f32>>);

/// What [`Gallery::repair`] found and did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct RepairReport {
    /// The catalog was damaged and rebuilt from the rows SQLite could read; the damaged file is
    /// kept beside it under this name.
    pub catalog_rebuilt: Option<String>,
    /// Rows the catalog copy could not read, per table.
    pub catalog_rows_lost: BTreeMap<String, u64>,
    /// Stored images that no row of the rebuilt catalog names (their rows were lost), moved to
    /// this folder of the gallery with their count, so that the open's sweep of leftovers does
    /// not delete the only copy a person could re-ingest.
    pub images_set_aside: Option<(String, usize)>,
    /// Graphs rebuilt from their segments' rows: the file and what was wrong.
    pub graphs_rebuilt: Vec<String>,
    /// Segments dropped because their rows were damaged: the file and what was wrong.
    pub segments_dropped: Vec<String>,
    /// Panoramas re-encoded from their stored images.
    pub panoramas_reencoded: Vec<i64>,
    /// Panoramas that could not be restored (their stored image is gone or damaged), now deleted.
    pub panoramas_lost: Vec<String>,
    /// The segment the re-encoded panoramas were sealed into.
    pub sealed_segment: Option<i64>,
}

impl RepairReport {
    pub fn repaired_anything(&self) -> bool {
        self.catalog_rebuilt.is_some()
            || !self.graphs_rebuilt.is_empty()
            || !self.segments_dropped.is_empty()
            || !self.panoramas_reencoded.is_empty()
            || !self.panoramas_lost.is_empty()
    }
}

impl Gallery {
    /// Repairs the gallery in `dir` from what is intact (see the module's text), then opens it for
    /// writing and seals what was re-encoded. `encode` is called only for panoramas whose
    /// descriptors are lost. Holds the gallery's write lock throughout.
    pub async fn repair(
        dir: &Path,
        encode: &mut dyn FnMut(&Reencode<'_>) -> anyhow::Result<Encoded>,
    ) -> anyhow::Result<RepairReport> {
        Self::preflight(dir, Access::Write)?;
        let mut report = RepairReport::default();
        let lock = super::open::take_lock(dir)?;
        let catalog = match open_catalog(dir, true).await {
            Ok(catalog) => catalog,
            Err(err) if err.chain().any(|c| c.downcast_ref::<Damaged>().is_some()) => {
                tracing::warn!(error = %format!("{err:#}"), "rebuilding the catalog from its readable rows");
                salvage_catalog(dir, &mut report).await?;
                let catalog = open_catalog(dir, true).await.context("the rebuilt catalog")?;
                report.images_set_aside = set_aside_unnamed_images(dir, &catalog).await?;
                catalog
            }
            Err(err) => return Err(err),
        };
        let config = super::open::read_config(&catalog).await?;
        let window_encoding = catalog.meta(WINDOW_ENCODING).await?;

        let mut todo: BTreeSet<i64> = BTreeSet::new();
        let mut dropped: Vec<SegmentRow> = Vec::new();
        let mut intact: BTreeMap<i64, i64> = BTreeMap::new();
        for s in catalog.segments().await? {
            match check_segment(dir, &s, &config.encoder) {
                Ok(_) => {
                    intact.insert(s.id, s.row_count);
                }
                Err(SegmentDamage::Graph { data, file, what }) => {
                    rebuild_graph(dir, &catalog, &s, &data).await.with_context(|| format!("rebuilding {file}"))?;
                    report.graphs_rebuilt.push(format!("{file}: {what}"));
                    intact.insert(s.id, s.row_count);
                }
                Err(SegmentDamage::Data { file, what }) => {
                    for w in catalog.segment_windows(s.id).await? {
                        if w.live {
                            todo.insert(w.panorama_id);
                        }
                    }
                    report.segments_dropped.push(format!("{file}: {what}"));
                    dropped.push(s);
                }
            }
        }
        // Panoramas whose windows a rebuilt catalog lost, or that point at a segment it lost.
        let mut windows: BTreeMap<i64, Vec<WindowLocation>> = BTreeMap::new();
        for w in catalog.live_windows().await? {
            windows.entry(w.panorama_id).or_default().push(w.location);
        }
        let panoramas: Vec<_> = catalog.panoramas().await?.into_iter().filter(|p| p.state == "ready").collect();
        for p in &panoramas {
            let coverage = super::open::record_from_row(p, super::snapshot::WindowSpan::Head { count: 0 })?.coverage;
            let planned = config.windows.plan_covering(p.width as u32, p.height as u32, coverage)?.len();
            let located = windows.get(&p.id).map(|ws| {
                ws.len() == planned
                    && ws.iter().all(|l| match l {
                        WindowLocation::Segment { segment_id, row } => {
                            intact.get(segment_id).is_some_and(|count| i64::from(*row) < *count)
                        }
                        WindowLocation::Head { descriptor } => !descriptor.is_empty(),
                    })
            });
            if located != Some(true) {
                todo.insert(p.id);
            }
        }

        for p in panoramas.iter().filter(|p| todo.contains(&p.id)) {
            let record = super::open::record_from_row(p, super::snapshot::WindowSpan::Head { count: 0 })?;
            let image = dir.join(&p.image_path);
            let restored = (|| {
                let sha = crate::sha256::file(&image)?;
                ensure!(
                    sha == p.image_sha256,
                    "stored image {} has sha256 {sha}, not {}",
                    p.image_path,
                    p.image_sha256
                );
                let request = Reencode {
                    panorama_id: p.id,
                    image: &image,
                    width: record.width,
                    height: record.height,
                    coverage: record.coverage,
                    config: &config,
                    window_encoding: window_encoding.as_deref(),
                };
                let (plan, descriptors) = encode(&request)?;
                let planned = config.windows.plan_covering(record.width, record.height, record.coverage)?;
                ensure!(plan == planned, "re-encoded windows do not follow the gallery's plan");
                ensure!(plan.len() == descriptors.len(), "{} windows, {} descriptors", plan.len(), descriptors.len());
                ensure!(descriptors.iter().flatten().all(|v| v.is_finite()), "non-finite descriptor values");
                Ok((plan, descriptors))
            })();
            match restored {
                Ok((plan, descriptors)) => {
                    let inserts: Vec<_> = plan
                        .iter()
                        .zip(&descriptors)
                        .map(|(w, d)| (w.index, w.yaw_deg, w.fov_deg, d.as_slice()))
                        .collect();
                    catalog.replace_windows_in_head(p.id, &inserts).await?;
                    report.panoramas_reencoded.push(p.id);
                }
                Err(err) => {
                    tracing::warn!(panorama = p.id, error = %format!("{err:#}"), "panorama cannot be restored");
                    catalog.tombstone_lost(p.id).await?;
                    catalog.replace_windows_in_head(p.id, &[]).await?;
                    report.panoramas_lost.push(format!("{}: {err:#}", p.id));
                }
            }
        }
        // A lost panorama keeps no windows; a tombstone without any is purged with the next.
        for s in &dropped {
            catalog.drop_segment(s.id).await?;
            remove_quietly(&dir.join(&s.file));
            if let Some(ann) = &s.ann_dir {
                remove_quietly(&dir.join(ann));
            }
        }
        catalog.close().await;
        drop(lock);

        // The normal open checks everything once more and sweeps what no row names.
        let gallery = Gallery::open(dir, Access::Write, None).await?;
        if !report.panoramas_reencoded.is_empty() {
            report.sealed_segment = gallery.seal().await?;
        }
        Ok(report)
    }
}

/// Rebuilds a segment's graph from its rows, in place of the damaged one, and records its checksum.
async fn rebuild_graph(dir: &Path, catalog: &Catalog, s: &SegmentRow, data: &Segment) -> anyhow::Result<()> {
    let ann_dir = s.ann_dir.as_ref().context("no graph to rebuild")?;
    let path = dir.join(ann_dir);
    let ann = rows_graph(data)?;
    // A crash after this removal leaves the graph missing: the next start refuses it and the next
    // repair rebuilds it again.
    if path.exists() {
        fs::remove_dir_all(&path).with_context(|| format!("removing {}", path.display()))?;
    }
    ann.dump(&path)?;
    let file_sum = super::checksum::of_file(&dir.join(&s.file))?;
    catalog.set_segment_checksums(s.id, &file_sum, Some(&AnnIndex::checksum(&path)?)).await
}

/// Copies every row SQLite can still read from the damaged catalog into a fresh one, and puts the
/// fresh one in its place; the damaged file is kept beside it (`catalog.sqlite.damaged-SECONDS`).
async fn salvage_catalog(dir: &Path, report: &mut RepairReport) -> anyhow::Result<()> {
    let damaged = dir.join(CATALOG);
    let part = crate::durable::part_path(&damaged);
    remove_sqlite_files(&part);
    let copy = padded_copy(&damaged)?;
    let fresh = Catalog::open(&part, true).await?;
    let lost = fresh.salvage_from(&copy).await;
    fresh.close().await;
    remove_sqlite_files(&copy);
    let lost = match lost {
        Ok(lost) => lost,
        Err(err) => {
            remove_sqlite_files(&part);
            return Err(err.context(format!(
                "the catalog cannot be rebuilt; {} is left as it was (restore it from a backup)",
                damaged.display()
            )));
        }
    };
    fs::File::open(&part)?.sync_all()?;
    let seconds = unix_seconds();
    let kept = format!("{CATALOG}.damaged-{seconds}");
    fs::rename(&damaged, dir.join(&kept)).context("moving the damaged catalog aside")?;
    for suffix in ["-wal", "-shm"] {
        let side = sidecar(&damaged, suffix);
        if side.exists() {
            fs::rename(&side, dir.join(format!("{kept}{suffix}")))?;
        }
    }
    crate::durable::publish(&part, &damaged)?;
    report.catalog_rebuilt = Some(kept);
    report.catalog_rows_lost = lost.into_iter().filter(|(_, n)| *n > 0).collect();
    Ok(())
}

/// Moves the stored images that the rebuilt catalog does not name into `images.unnamed-SECONDS/`
/// (beside `images/`, which the sweep at open does not enter), keeping their shard and name.
async fn set_aside_unnamed_images(dir: &Path, catalog: &Catalog) -> anyhow::Result<Option<(String, usize)>> {
    let images = super::open::unnamed_files(dir, catalog).await?.images;
    if images.is_empty() {
        return Ok(None);
    }
    let seconds = unix_seconds();
    let folder = format!("{IMAGES}.unnamed-{seconds}");
    let mut touched: BTreeSet<PathBuf> = BTreeSet::new();
    for image in &images {
        let relative = image.strip_prefix(dir.join(IMAGES)).unwrap_or(image);
        let target = dir.join(&folder).join(relative);
        if let Some(parent) = target.parent() {
            fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
        }
        fs::rename(image, &target).with_context(|| format!("setting {} aside", image.display()))?;
        touched.extend(image.parent().map(Path::to_path_buf));
        touched.extend(target.parent().map(Path::to_path_buf));
    }
    // The renames last only once every directory they changed is synced.
    touched.insert(dir.join(&folder));
    touched.insert(dir.to_path_buf());
    for changed in &touched {
        crate::durable::sync_dir(changed)?;
    }
    tracing::warn!(count = images.len(), folder, "stored images whose catalog rows were lost were set aside");
    Ok(Some((folder, images.len())))
}

/// A copy of the damaged catalog (and its WAL) to read from, grown back with zeros to the length
/// its header declares: SQLite refuses every read of a file shorter than that, while the missing
/// pages of a padded one fail only the reads that touch them.
fn padded_copy(damaged: &Path) -> anyhow::Result<PathBuf> {
    let copy = sidecar(damaged, ".salvage");
    remove_sqlite_files(&copy);
    fs::copy(damaged, &copy).context("copying the damaged catalog")?;
    let wal = sidecar(damaged, "-wal");
    if wal.exists() {
        fs::copy(&wal, sidecar(&copy, "-wal"))?;
    }
    let header = fs::read(&copy)?.into_iter().take(100).collect::<Vec<u8>>();
    if header.len() == 100 {
        let page_size = match u16::from_be_bytes([header[16], header[17]]) {
            1 => 65536,
            n => u64::from(n),
        };
        let pages = u64::from(u32::from_be_bytes([header[28], header[29], header[30], header[31]]));
        let declared = page_size * pages;
        let file = fs::OpenOptions::new().write(true).open(&copy)?;
        if file.metadata()?.len() < declared && declared <= 1 << 40 {
            file.set_len(declared)?;
        }
    }
    Ok(copy)
}

fn sidecar(db: &Path, suffix: &str) -> PathBuf {
    let mut name = db.as_os_str().to_os_string();
    name.push(suffix);
    PathBuf::from(name)
}

fn remove_sqlite_files(db: &Path) {
    for suffix in ["", "-wal", "-shm"] {
        let path = sidecar(db, suffix);
        if path.exists() {
            remove_quietly(&path);
        }
    }
}

/// Seconds since the epoch, naming what a repair keeps aside (0 on a clock before 1970).
fn unix_seconds() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gallery::{IndexedPanorama, PanoramaMeta};
    use crate::windows::{WindowConfig, WindowKind};

    fn config() -> GalleryConfig {
        GalleryConfig {
            encoder: EncoderId("mobilenetv2/mean/224x224/bilinear".into()),
            windows: WindowConfig::ring(WindowKind::Band, 4, 64, 64),
            dtype: crate::gallery::Dtype::F32,
        }
    }

    /// Four windows a panorama, their descriptors made from its number.
    fn descriptors(n: usize) -> Vec<Vec<f32>> {
        (0..4)
            .map(|w| {
                let v: Vec<f32> = (0..8).map(|j| ((n * 7 + w * 3 + j * 5) % 11) as f32 + 0.5).collect();
                let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
                v.into_iter().map(|x| x / norm).collect()
            })
            .collect()
    }

    /// A gallery of three sealed panoramas; returns their ids.
    async fn build(dir: &Path) -> Vec<i64> {
        let config = config();
        let gallery = Gallery::open(dir, Access::Write, Some(&config)).await.unwrap();
        let plan = config.windows.plan_covering(512, 256, None).unwrap();
        let mut ids = Vec::new();
        for n in 0..3 {
            let bytes = format!("panorama {n}").into_bytes();
            let descriptors = descriptors(n);
            let outcome = gallery
                .add(IndexedPanorama {
                    meta: PanoramaMeta::default(),
                    width: 512,
                    height: 256,
                    image_bytes: &bytes,
                    image_extension: "jpg",
                    image_sha256: crate::sha256::hex(bytes.as_slice()).unwrap(),
                    windows: &plan,
                    descriptors: &descriptors,
                    reserved_id: None,
                    local_features: None,
                })
                .await
                .unwrap();
            ids.push(outcome.panorama_id());
        }
        gallery.seal().await.unwrap();
        ids
    }

    fn damaged_file(err: &anyhow::Error) -> Option<String> {
        err.chain().find_map(|c| c.downcast_ref::<Damaged>()).map(|d| d.file.clone())
    }

    #[tokio::test]
    async fn a_gallery_sealed_before_checksums_opens_and_gets_them() {
        let dir = tempfile::tempdir().unwrap();
        build(dir.path()).await;
        let catalog = Catalog::open(&dir.path().join(CATALOG), true).await.unwrap();
        catalog.forget_checksums().await.unwrap();
        catalog.close().await;
        // A reader builds the graph from the rows rather than trusting the dump.
        let reader = Gallery::open(dir.path(), Access::ReadOnly, None).await.unwrap();
        assert_eq!(reader.snapshot().panorama_count(), 3);
        drop(reader);
        // A writer records the checksums, so damage is found from now on.
        drop(Gallery::open(dir.path(), Access::Write, None).await.unwrap());
        let catalog = Catalog::open(&dir.path().join(CATALOG), false).await.unwrap();
        let segment = catalog.segments().await.unwrap().remove(0);
        assert!(segment.file_sha256.is_some() && segment.ann_sha256.is_some(), "{segment:?}");
        catalog.close().await;
        let graph = dir.path().join(segment.ann_dir.unwrap()).join("graph.flat");
        let mut bytes = fs::read(&graph).unwrap();
        let last = bytes.len() - 3;
        bytes[last] ^= 0x10;
        fs::write(&graph, bytes).unwrap();
        let err = Gallery::open(dir.path(), Access::ReadOnly, None).await.err().unwrap();
        assert_eq!(damaged_file(&err).as_deref(), Some("segments/seg-000001.ann"), "{err:#}");
        assert!(format!("{err:#}").contains("panoloc gallery verify --repair"), "{err:#}");
    }

    /// A gallery sealed before the flat graph and BLAKE3: sha256 records and an hnsw_rs dump.
    /// Start-up checks the dump against its sha256 and loads it; it finds every row itself.
    #[tokio::test]
    async fn a_segment_with_an_hnsw_rs_dump_and_sha256_records_still_opens() {
        let dir = tempfile::tempdir().unwrap();
        build(dir.path()).await;
        let catalog = Catalog::open(&dir.path().join(CATALOG), true).await.unwrap();
        let segment = catalog.segments().await.unwrap().remove(0);
        let data = Segment::open(&dir.path().join(&segment.file)).unwrap();
        let rows: Vec<Vec<f32>> = (0..data.len()).map(|r| data.row(r)).collect();
        let refs: Vec<&[f32]> = rows.iter().map(Vec::as_slice).collect();
        let ann_dir = dir.path().join(segment.ann_dir.as_ref().unwrap());
        fs::remove_dir_all(&ann_dir).unwrap();
        super::super::ann::write_legacy_dump(&refs, &ann_dir);
        let file_sha = crate::sha256::file(&dir.path().join(&segment.file)).unwrap();
        catalog
            .set_segment_checksums(segment.id, &file_sha, Some(&AnnIndex::legacy_sha256(&ann_dir).unwrap()))
            .await
            .unwrap();
        let segment = catalog.segments().await.unwrap().remove(0);
        catalog.close().await;
        let encoder = data.encoder().clone();
        let (data, ann) = check_segment(dir.path(), &segment, &encoder).map_err(|d| d.error(dir.path())).unwrap();
        let ann = ann.unwrap();
        for (r, row) in rows.iter().enumerate() {
            // Some of these rows are equal: the best match must be the query's own vector.
            let best = ann.search(row, 1, 16, &data)[0].0 as usize;
            assert_eq!(&rows[best], row, "row {r}: the graph's best is row {best}");
        }
        let gallery = Gallery::open(dir.path(), Access::ReadOnly, None).await.unwrap();
        assert_eq!(gallery.snapshot().panorama_count(), 3);
        assert!(gallery.verify().await.unwrap().is_empty());
        drop(gallery);
        // The same dump with one byte changed is refused by its sha256.
        let file = ann_dir.join("ann.hnsw.data");
        let mut bytes = fs::read(&file).unwrap();
        let middle = bytes.len() / 2;
        bytes[middle] ^= 0x01;
        fs::write(&file, bytes).unwrap();
        let err = Gallery::open(dir.path(), Access::ReadOnly, None).await.err().unwrap();
        assert_eq!(damaged_file(&err).as_deref(), Some(segment.ann_dir.as_deref().unwrap()), "{err:#}");
    }

    #[tokio::test]
    async fn a_damaged_segment_is_refused_and_its_panoramas_re_encoded() {
        let dir = tempfile::tempdir().unwrap();
        let ids = build(dir.path()).await;
        let segment = dir.path().join("segments/seg-000001.seg");
        let mut bytes = fs::read(&segment).unwrap();
        // One flipped bit in a row: the length is right, only the checksum can tell.
        bytes[300] ^= 0x01;
        fs::write(&segment, bytes).unwrap();
        let err = Gallery::open(dir.path(), Access::Write, None).await.err().unwrap();
        assert_eq!(damaged_file(&err).as_deref(), Some("segments/seg-000001.seg"), "{err:#}");

        let mut asked = Vec::new();
        let report = Gallery::repair(dir.path(), &mut |request| {
            asked.push(request.panorama_id);
            let n = ids.iter().position(|id| *id == request.panorama_id).unwrap();
            let plan = request.config.windows.plan_covering(request.width, request.height, request.coverage)?;
            Ok((plan, descriptors(n)))
        })
        .await
        .unwrap();
        assert_eq!(asked, ids, "each panorama of the damaged segment is re-encoded once");
        assert_eq!(report.segments_dropped.len(), 1, "{report:?}");
        assert!(report.sealed_segment.is_some() && report.panoramas_lost.is_empty(), "{report:?}");
        let gallery = Gallery::open(dir.path(), Access::ReadOnly, None).await.unwrap();
        assert!(gallery.verify().await.unwrap().is_empty());
        let snapshot = gallery.snapshot();
        for (n, id) in ids.iter().enumerate() {
            let p = snapshot.panorama(*id).unwrap();
            let scores = crate::gallery::StoreView::window_scores(&*snapshot, &[p], &descriptors(n)[0]).unwrap();
            assert!((scores[0][0] - 1.0).abs() < 1e-5, "panorama {id} has its descriptors back: {scores:?}");
        }
    }
}
