//! The offline indexer: panorama files in, window descriptors in the gallery out.
//!
//! A producer thread reads, hashes, decodes and renders panoramas (rayon across files), encodes
//! each panorama's windows as one batch, and hands the results to the async side, which commits
//! each panorama in its own transaction. Files already in the gallery (same sha256) are skipped
//! before decoding, so re-running an interrupted index resumes it. A bad file is reported and
//! skipped; it never stops the run.

pub mod fit;
pub mod sources;

use std::collections::HashSet;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, bail};
use rayon::prelude::*;
use serde::Serialize;

pub use sources::{SourcePanorama, discover, scan};

use crate::encoder::{Descriptor, Encoder, preprocess};
use crate::gallery::{AddOutcome, IndexedPanorama, LocalFeatureView, Store, StoreView};
use crate::progress::{Progress, Unit};
use crate::rerank::codec::LocalCodec;
use crate::windows::{Coverage, Window, WindowConfig, WindowKind, crop_wrapped};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IndexOptions {
    /// Encode band windows from one shared CNN feature map (Orhan et al.) instead of one by one.
    /// Band windows only.
    pub shared_map: bool,
    /// Redraw a progress line on stderr (when it is a terminal).
    pub progress: bool,
    /// Panoramas decoded at once.
    pub parallel_decode: usize,
    pub max_pixels: u64,
}

impl Default for IndexOptions {
    fn default() -> Self {
        Self { shared_map: false, progress: true, parallel_decode: 2, max_pixels: preprocess::DEFAULT_MAX_PIXELS }
    }
}

/// What one run did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct IndexReport {
    pub added: usize,
    pub skipped_duplicates: usize,
    pub failed: Vec<IndexFailure>,
    pub windows: usize,
    pub seconds: f64,
}

/// A panorama that was not indexed, or a manifest row that named none (then `line` is its line).
#[derive(Debug, Clone, Serialize)]
pub struct IndexFailure {
    pub file: PathBuf,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub line: Option<u64>,
    pub error: String,
}

impl From<sources::RejectedRow> for IndexFailure {
    fn from(row: sources::RejectedRow) -> Self {
        Self { file: row.manifest, line: Some(row.line), error: row.error }
    }
}

impl std::fmt::Display for IndexFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.line {
            Some(line) => write!(f, "{} line {line}: {}", self.file.display(), self.error),
            None => write!(f, "{}: {}", self.file.display(), self.error),
        }
    }
}

/// A panorama decoded and encoded, waiting to be committed.
struct Prepared {
    source: SourcePanorama,
    bytes: Vec<u8>,
    sha256: String,
    width: u32,
    height: u32,
    windows: Vec<Window>,
    descriptors: Vec<Vec<f32>>,
    local_features: Option<Vec<u8>>,
}

enum Work {
    Ready(Box<Prepared>),
    Duplicate,
    Failed(IndexFailure),
}

/// Indexes `sources` into `gallery` with `encoder` (which must be the gallery's), then seals. With
/// `local` (see [`local_codec`]), each panorama's local features are stored with it for re-ranking.
pub async fn index(
    gallery: &impl Store,
    encoder: Arc<Encoder>,
    sources: Vec<SourcePanorama>,
    options: IndexOptions,
    local: Option<LocalCodec>,
) -> anyhow::Result<IndexReport> {
    let config = gallery.config();
    config.encoder.ensure_same(encoder.id())?;
    if options.shared_map && (config.windows.kind != WindowKind::Band || config.windows.bank_count() > 1) {
        // Gnomonic views are separate renders; strip windows live on a squashed copy, not the band.
        bail!("a shared feature map needs one bank of band windows");
    }
    if local.is_some() && options.shared_map {
        bail!("local features need per-window encoding, not a shared map");
    }
    if let Some(codec) = &local {
        gallery.set_local_layout(codec.layout()).await?;
    }
    let encoding = if options.shared_map { "shared-map" } else { "per-window" };
    gallery.set_window_encoding(encoding).await?;
    let known: HashSet<String> = gallery.snapshot().panoramas().map(|p| p.image_sha256.clone()).collect();
    let total = sources.len();
    let start = Instant::now();
    let (tx, mut rx) = tokio::sync::mpsc::channel::<Work>(4);
    let windows = config.windows;
    let producer = std::thread::spawn(move || {
        for chunk in sources.chunks(options.parallel_decode.max(1)) {
            let decoded: Vec<_> = chunk.par_iter().map(|s| read_and_render(s, &windows, &known, &options)).collect();
            for item in decoded {
                let work = match item {
                    Ok(Some(rendered)) => match encode(&encoder, rendered, &options, local.as_ref()) {
                        Ok(prepared) => Work::Ready(Box::new(prepared)),
                        Err(failure) => Work::Failed(failure),
                    },
                    Ok(None) => Work::Duplicate,
                    Err(failure) => Work::Failed(failure),
                };
                if tx.blocking_send(work).is_err() {
                    return;
                }
            }
        }
    });

    let mut report = IndexReport::default();
    let progress = Progress::new("indexing", total as u64, Unit::Items("panoramas"), options.progress);
    while let Some(work) = rx.recv().await {
        match work {
            Work::Ready(p) => {
                let file = p.source.path.clone();
                let extension = file.extension().and_then(|e| e.to_str()).unwrap_or("jpg").to_ascii_lowercase();
                let outcome = gallery
                    .add(IndexedPanorama {
                        meta: p.source.meta,
                        width: p.width,
                        height: p.height,
                        image_bytes: &p.bytes,
                        image_extension: if extension == "jpeg" { "jpg" } else { &extension },
                        image_sha256: p.sha256,
                        windows: &p.windows,
                        descriptors: &p.descriptors,
                        reserved_id: None,
                        local_features: p.local_features.as_deref(),
                    })
                    .await;
                match outcome {
                    Ok(AddOutcome::Added(_)) => {
                        report.added += 1;
                        report.windows += p.windows.len();
                    }
                    Ok(AddOutcome::Duplicate(_)) => report.skipped_duplicates += 1,
                    Err(err) => report.failed.push(IndexFailure { file, line: None, error: format!("{err:#}") }),
                }
            }
            Work::Duplicate => report.skipped_duplicates += 1,
            Work::Failed(failure) => {
                // Debug only: the caller lists the failures once, at the end (the progress line
                // counts them meanwhile), so each is not printed twice.
                tracing::debug!(file = %failure.file.display(), error = %failure.error, "skipped");
                report.failed.push(failure);
            }
        }
        show_counts(&progress, &report);
    }
    producer.join().map_err(|_| anyhow::anyhow!("the indexing thread panicked"))?;
    progress.finish();
    gallery.seal().await.context("sealing the new windows into a segment")?;
    report.seconds = start.elapsed().as_secs_f64();
    Ok(report)
}

struct Rendered {
    source: SourcePanorama,
    bytes: Vec<u8>,
    sha256: String,
    width: u32,
    height: u32,
    panorama: image::RgbImage,
    windows: Vec<Window>,
    crops: Vec<image::RgbImage>,
}

fn fail(source: &SourcePanorama, err: anyhow::Error) -> IndexFailure {
    IndexFailure { file: source.path.clone(), line: None, error: format!("{err:#}") }
}

fn read_and_render(
    source: &SourcePanorama,
    config: &WindowConfig,
    known: &HashSet<String>,
    options: &IndexOptions,
) -> Result<Option<Rendered>, IndexFailure> {
    let bytes = std::fs::read(&source.path).map_err(|e| fail(source, e.into()))?;
    let sha256 = crate::sha256::hex(bytes.as_slice()).map_err(|e| fail(source, e.into()))?;
    if known.contains(&sha256) {
        return Ok(None);
    }
    let panorama = preprocess::decode_image(&bytes, options.max_pixels).map_err(|e| fail(source, e))?;
    let (width, height) = panorama.dimensions();
    let coverage = source.meta.coverage;
    let (windows, crops) = if options.shared_map {
        if coverage.is_some_and(|c| !c.wraps()) {
            // The shared map pads the band cyclically, which a partial panorama cannot be.
            return Err(fail(source, anyhow::anyhow!("a shared feature map needs a panorama that covers 360°")));
        }
        (config.plan_covering(width, height, coverage).map_err(|e| fail(source, e))?, Vec::new())
    } else {
        config.render_covering(&panorama, coverage).map_err(|e| fail(source, e))?
    };
    Ok(Some(Rendered { source: source.clone(), bytes, sha256, width, height, panorama, windows, crops }))
}

fn encode(
    encoder: &Encoder,
    r: Rendered,
    options: &IndexOptions,
    local: Option<&LocalCodec>,
) -> Result<Prepared, IndexFailure> {
    let encoded = if options.shared_map {
        encode_band(encoder, &r.panorama, &r.windows).map(|d| (d, None))
    } else {
        encode_windows(encoder, &r.crops, local)
    };
    let (descriptors, local_features) = encoded.map_err(|e| fail(&r.source, e))?;
    Ok(Prepared {
        local_features,
        source: r.source,
        bytes: r.bytes,
        sha256: r.sha256,
        width: r.width,
        height: r.height,
        windows: r.windows,
        descriptors: descriptors.into_iter().map(|d| d.values).collect(),
    })
}

/// Whether `encoder` gives the patch features that local features are made of (DINOv2).
pub fn has_local_features(encoder: &Encoder) -> bool {
    encoder.config().model == crate::weights::ModelKind::Dinov2S14
}

/// The pinned local-features codec of `encoder`'s patch features (DINOv2's 384-d, one a 14 px patch).
pub fn local_codec(encoder: &Encoder) -> anyhow::Result<LocalCodec> {
    let config = encoder.config();
    let (w, h) = (config.preprocess.width, config.preprocess.height);
    if !has_local_features(encoder) {
        bail!("local features are a transformer's patch features; {} has none", config.model);
    }
    Ok(LocalCodec::pinned(encoder.id().clone(), 384, ((h / 14) as usize, (w / 14) as usize)))
}

/// Encodes one panorama's rendered windows and, with `local`, their local-features blob for the
/// store: `index`, `gallery local-features` and the ingest worker all encode through here.
fn encode_windows(
    encoder: &Encoder,
    crops: &[image::RgbImage],
    local: Option<&LocalCodec>,
) -> anyhow::Result<(Vec<Descriptor>, Option<Vec<u8>>)> {
    let Some(codec) = local else {
        return Ok((encoder.encode_images(crops)?, None));
    };
    let (descriptors, patches) = encoder.encode_images_with_patches(crops)?;
    let patches = patches.context("the encoder gave no patch features")?;
    let grid = codec.layout().grid;
    if patches.grid != grid {
        bail!("windows give a {:?} patch grid; the local features are {grid:?}", patches.grid);
    }
    Ok((descriptors, Some(codec.encode_panorama(&patches.images)?)))
}

/// What [`local_features`] did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct LocalFeaturesReport {
    pub written: usize,
    pub already_there: usize,
    pub windows: usize,
    pub bytes_per_window: usize,
    pub seconds: f64,
}

/// Stores the local features of every live panorama of `gallery` (either store) that has none yet,
/// from its stored image (rendered as at indexing): what turns re-ranking on for a gallery indexed
/// without.
pub async fn local_features(
    gallery: &impl Store,
    encoder: &Encoder,
    progress: bool,
) -> anyhow::Result<LocalFeaturesReport> {
    let config = gallery.config();
    config.encoder.ensure_same(encoder.id())?;
    let codec = local_codec(encoder)?;
    gallery.set_local_layout(codec.layout()).await?;
    let snapshot = gallery.snapshot();
    let live: Vec<_> = snapshot.panoramas().cloned().collect();
    let first_windows: Vec<_> = live.iter().map(|p| (&**p, 0)).collect();
    let stored = snapshot.local_windows(&first_windows)?;
    let todo: Vec<_> = live.iter().zip(stored).filter(|(_, s)| s.is_none()).map(|(p, _)| p).collect();
    let mut report = LocalFeaturesReport {
        already_there: live.len() - todo.len(),
        bytes_per_window: codec.layout().window_bytes(),
        ..Default::default()
    };
    let start = Instant::now();
    let shown = Progress::new("local features", todo.len() as u64, Unit::Items("panoramas"), progress);
    for p in todo {
        let bytes = gallery.read_image(&p.image_path, &p.image_sha256).await?;
        let panorama = preprocess::decode_image(&bytes, preprocess::DEFAULT_MAX_PIXELS)?;
        let (windows, crops) = config.windows.render_covering(&panorama, p.coverage)?;
        let planned = snapshot.windows_of(p)?;
        if windows.len() != planned.len() {
            bail!("panorama {} renders {} windows, the gallery holds {}", p.id, windows.len(), planned.len());
        }
        let (_, blob) = encode_windows(encoder, &crops, Some(&codec))?;
        gallery.put_local_features(p, &blob.context("no local features encoded")?).await?;
        report.written += 1;
        report.windows += windows.len();
        shown.inc(1);
    }
    shown.finish();
    report.seconds = start.elapsed().as_secs_f64();
    Ok(report)
}

/// Re-encodes a stored panorama for [`crate::gallery::Gallery::repair`] (whose segment was damaged), decoded, cut
/// and encoded as indexing did, so its descriptors are the ones it had.
pub fn reencode(encoder: &Encoder, request: &crate::gallery::Reencode<'_>) -> anyhow::Result<crate::gallery::Encoded> {
    request.config.encoder.ensure_same(encoder.id())?;
    let bytes = std::fs::read(request.image).with_context(|| format!("reading {}", request.image.display()))?;
    // The image was accepted once; its size is not in question now.
    let panorama = preprocess::decode_image(&bytes, u64::MAX)?;
    let shared_map = request.window_encoding == Some("shared-map");
    let encoded = encode_panorama(encoder, &request.config.windows, &panorama, request.coverage, shared_map, None)?;
    Ok((encoded.windows, encoded.descriptors))
}

/// The index's counts after each panorama, shown beside its progress.
fn show_counts(progress: &Progress, report: &IndexReport) {
    progress.set_message(format!(
        "added {}  skipped {}  failed {}",
        report.added,
        report.skipped_duplicates,
        report.failed.len()
    ));
    progress.inc(1);
}

/// One panorama's windows and descriptors, as [`encode_panorama`] gives them.
pub struct EncodedPanorama {
    pub windows: Vec<Window>,
    pub descriptors: Vec<Vec<f32>>,
    /// The local-features blob (when one was asked for), for the caller to add with the panorama.
    pub local_features: Option<Vec<u8>>,
}

/// Renders and encodes the windows of one decoded panorama (of the declared `coverage`; None: a
/// full 2:1 one): what the service's ingest worker runs for each upload. `shared_map` as in
/// [`IndexOptions`], for a panorama that covers 360° (a partial one is rendered window by window).
/// With `local`, the windows' local features are encoded too.
pub fn encode_panorama(
    encoder: &Encoder,
    config: &WindowConfig,
    panorama: &image::RgbImage,
    coverage: Option<Coverage>,
    shared_map: bool,
    local: Option<&LocalCodec>,
) -> anyhow::Result<EncodedPanorama> {
    let (width, height) = panorama.dimensions();
    // The shared map pads the band cyclically, which a partial panorama cannot be.
    if shared_map && coverage.is_none_or(|c| c.wraps()) {
        let windows = config.plan_covering(width, height, coverage)?;
        let descriptors = encode_band(encoder, panorama, &windows)?.into_iter().map(|d| d.values).collect();
        return Ok(EncodedPanorama { windows, descriptors, local_features: None });
    }
    let (windows, crops) = config.render_covering(panorama, coverage)?;
    let (descriptors, local_features) = encode_windows(encoder, &crops, local)?;
    Ok(EncodedPanorama { windows, descriptors: descriptors.into_iter().map(|d| d.values).collect(), local_features })
}

/// Encodes band windows from one shared CNN feature map over the panorama's horizon band.
fn encode_band(encoder: &Encoder, panorama: &image::RgbImage, windows: &[Window]) -> anyhow::Result<Vec<Descriptor>> {
    let band_box = windows.first().map(|w| w.bbox).context("no windows")?;
    let band = crop_wrapped(panorama, 0, band_box.y, panorama.width(), band_box.height);
    let spans: Vec<(u32, u32)> = windows.iter().map(|w| (w.bbox.x, w.bbox.width)).collect();
    encoder.encode_band_windows(&band, &spans)
}
