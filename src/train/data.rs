//! The training data, encoded once and cached on disk: what comes before the trained part is
//! frozen, so a window's or a query's descriptor (for a head), patch features (for NetVLAD and
//! GeM) or residual stream entering the first trained block (for blocks) never change, and an
//! epoch reads them back instead of running DINOv2 again (an epoch then costs seconds to minutes,
//! not the hour of encoding).
//!
//! The caches are safetensors files named by a digest of what decides their content (the encoder
//! id, the window plan, and each input file's path and size), so another configuration or another
//! input list builds its own cache rather than reading a stale one.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use safetensors::{Dtype, SafeTensors, tensor::TensorView};

use super::mining::PanoramaPlace;
use crate::encoder::{Encoder, EncoderId, preprocess};
use crate::eval::query_set::{QuerySetOptions, write_query_set};
use crate::eval::{self, QueryTruth};
use crate::indexer::SourcePanorama;
use crate::indexer::fit::windows_of;
use crate::progress::{Progress, Unit};
use crate::windows::WindowConfig;

/// Where training queries come from.
#[derive(Debug, Clone)]
pub enum QueryInput {
    /// A query set rendered once from the training panoramas by `make-queries`' code (the `hard`
    /// protocol's augmentations for `--synthetic-queries`, `neighbour` for `--neighbour-queries`).
    Rendered(QuerySetOptions),
    /// Photos listed by a query CSV or a Pitts250k-P2E `queries_split` folder, with coordinates.
    Listed(PathBuf),
}

/// What is cached per window and per query: what the trained part takes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cached {
    /// The encoder's descriptor (a head trains on it).
    Descriptors,
    /// The backbone's features per position, [positions, channels] (NetVLAD and GeM train on them).
    Patches,
    /// A transformer's residual stream entering `block` (1-based), [tokens, channels] with the
    /// class token first: fine-tuning the blocks from there on runs them alone.
    Hidden { block: usize },
    /// The image as the backbone takes it, [3, H, W] ImageNet-normalised: training the whole
    /// backbone, its embedding included, runs it all from there.
    Pixels,
}

impl Cached {
    /// What is cached of each of `images` (windows or queries alike), one row each.
    fn encode(self, encoder: &Encoder, images: &[image::RgbImage]) -> anyhow::Result<Vec<Vec<f32>>> {
        match self {
            Self::Descriptors => Ok(encoder.encode_images(images)?.into_iter().map(|d| d.values).collect()),
            Self::Patches => encoder.position_features(images),
            Self::Hidden { block } => encoder.hidden_entering(images, block),
            Self::Pixels => encoder.pixels(images),
        }
    }
}

/// Everything an epoch reads: the panoramas' places and windows' cached items, and the queries'
/// ground truth and cached items, all from one encoder.
pub struct TrainingData {
    pub encoder: EncoderId,
    /// What the items are.
    pub cached: Cached,
    /// The values of one cached item (a window's or a query's).
    pub dim: usize,
    /// Their shape: [dim] for descriptors, [positions, channels] for patch features.
    pub item_shape: Vec<usize>,
    pub places: Vec<PanoramaPlace>,
    pub windows_per_panorama: usize,
    /// [panoramas * windows_per_panorama * dim], row-major.
    pub windows: Vec<f32>,
    pub queries: Vec<QueryTruth>,
    /// [queries * dim], row-major.
    pub query_descriptors: Vec<f32>,
}

impl TrainingData {
    /// The window descriptors of panorama `p`: [windows_per_panorama * dim].
    pub fn windows_of(&self, p: usize) -> &[f32] {
        let n = self.windows_per_panorama * self.dim;
        &self.windows[p * n..(p + 1) * n]
    }

    pub fn query(&self, q: usize) -> &[f32] {
        &self.query_descriptors[q * self.dim..(q + 1) * self.dim]
    }

    /// Refuses unless the items are features per position of `readout` (the encoder id's first
    /// part), of `channels` each when given; `what` names the model that needs them.
    pub fn ensure_features_of(&self, readout: &str, channels: Option<usize>, what: &str) -> anyhow::Result<()> {
        let ours = self.encoder.0.split('/').next().unwrap_or_default();
        let shaped = self.item_shape.len() == 2 && channels.is_none_or(|c| self.item_shape[1] == c);
        if ours != readout || !shaped {
            let channels = channels.map(|c| format!("{c}-d ")).unwrap_or_default();
            bail!(
                "{what} takes {channels}features per position of {readout}; the training data is {:?} of {}",
                self.item_shape,
                self.encoder
            );
        }
        Ok(())
    }
}

/// Encodes (or reads back from `dir`) the windows of `sources` and the queries of `inputs`, as
/// `what` says. Every panorama must have the same number of windows (full 360° panoramas do).
pub fn prepare(
    encoder: &Encoder,
    windows: &WindowConfig,
    sources: &[SourcePanorama],
    inputs: &[QueryInput],
    what: Cached,
    dir: &Path,
    progress: bool,
) -> anyhow::Result<TrainingData> {
    if sources.is_empty() {
        bail!("no training panoramas");
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let item_shape = match what {
        Cached::Descriptors => vec![encoder.dim()],
        Cached::Patches => {
            let (positions, channels) = encoder.config().position_shape();
            vec![positions, channels]
        }
        Cached::Hidden { .. } => {
            let (positions, channels) = encoder.config().position_shape();
            vec![1 + positions, channels]
        }
        Cached::Pixels => {
            let p = encoder.config().preprocess;
            vec![3, p.height as usize, p.width as usize]
        }
    };
    let dim: usize = item_shape.iter().product();
    // Patch features do not depend on the aggregator, but the cache is one encoder's all the same.
    let (stem, kind) = match what {
        Cached::Descriptors => (String::new(), String::new()),
        Cached::Patches => ("patches-".to_string(), "\npatches".to_string()),
        Cached::Hidden { block } => (format!("hidden{block}-"), format!("\nhidden entering block {block}")),
        Cached::Pixels => ("pixels-".to_string(), "\npixels".to_string()),
    };
    let inputs_key = files_key(sources.iter().map(|s| s.path.as_path()))?;
    let window_key = format!("{}{kind}\n{windows:?}\n{inputs_key}", encoder.id());
    let bar = Progress::new("encoding windows", sources.len() as u64, Unit::Items("panoramas"), progress);
    let mut per_panorama = None;
    let windows_flat = cached(&dir.join(format!("{stem}windows")), &window_key, dim, || {
        let mut out = Vec::new();
        for source in sources {
            let rows = windows_of(source, windows)
                .and_then(|crops| what.encode(encoder, &crops))
                .with_context(|| format!("encoding the windows of {}", source.path.display()))?;
            check_window_count(&mut per_panorama, rows.len(), source)?;
            if let Some(row) = rows.iter().find(|r| r.len() != dim) {
                bail!("{} gives {} values a window, not {item_shape:?}", encoder.id(), row.len());
            }
            rows.iter().for_each(|r| out.extend_from_slice(r));
            bar.inc(1);
        }
        Ok(out)
    })?;
    bar.finish();
    if windows_flat.len() % (sources.len() * dim) != 0 {
        bail!("the window cache does not divide into {} panoramas", sources.len());
    }
    let windows_per_panorama = windows_flat.len() / (sources.len() * dim);

    let mut queries = Vec::new();
    for input in inputs {
        queries.extend(match input {
            QueryInput::Rendered(options) => rendered(sources, options, &dir.join("queries"), &inputs_key)?,
            QueryInput::Listed(path) => eval::load_queries(path, None)?,
        });
    }
    if queries.is_empty() {
        bail!("no training queries: give --synthetic-queries, --neighbour-queries or --queries");
    }
    // Training panoramas are not in a gallery yet, so a gallery id names nothing here.
    if let Some(q) = queries.iter().find(|q| !q.panorama_ids.is_empty() || !q.excluded_ids.is_empty()) {
        bail!(
            "{} names panoramas by gallery id; training queries name them by external id or by position",
            q.file.display()
        );
    }
    let query_key = format!("{}{kind}\n{}", encoder.id(), files_key(queries.iter().map(|q| q.file.as_path()))?);
    let bar = Progress::new("encoding queries", queries.len() as u64, Unit::Items("queries"), progress);
    let query_descriptors = cached(&dir.join(format!("{stem}queries")), &query_key, dim, || {
        let mut out = Vec::new();
        for chunk in queries.chunks(8) {
            let images = chunk
                .iter()
                .map(|q| preprocess::open_image(&q.file, preprocess::DEFAULT_MAX_PIXELS))
                .collect::<anyhow::Result<Vec<_>>>()?;
            what.encode(encoder, &images)?.iter().for_each(|row| out.extend_from_slice(row));
            bar.inc(chunk.len() as u64);
        }
        Ok(out)
    })?;
    bar.finish();
    let places = sources
        .iter()
        .map(|s| PanoramaPlace { external_id: s.meta.external_id.clone(), position: s.meta.position })
        .collect();
    Ok(TrainingData {
        encoder: encoder.id().clone(),
        cached: what,
        dim,
        item_shape,
        places,
        windows_per_panorama,
        windows: windows_flat,
        queries,
        query_descriptors,
    })
}

fn check_window_count(expected: &mut Option<usize>, got: usize, source: &SourcePanorama) -> anyhow::Result<()> {
    match *expected {
        None => *expected = Some(got),
        Some(n) if n != got => bail!(
            "{} has {got} windows where the others have {n}; training needs the same window count for every panorama",
            source.path.display()
        ),
        Some(_) => {}
    }
    Ok(())
}

/// Renders a query set once into `root` (kept and reused: a folder per protocol, seed, count and
/// input list) and reads its ground truth.
fn rendered(
    sources: &[SourcePanorama],
    options: &QuerySetOptions,
    root: &Path,
    inputs_key: &str,
) -> anyhow::Result<Vec<QueryTruth>> {
    let name = format!(
        "{}-seed{}-per{}-r{}-{}",
        options.protocol,
        options.seed,
        options.per_panorama,
        options.neighbour_radius_m,
        &crate::sha256::hex(inputs_key.as_bytes())?[..12]
    );
    let dir = root.join(name);
    let done = dir.join(".done");
    if !done.exists() {
        if dir.exists() {
            std::fs::remove_dir_all(&dir).with_context(|| format!("removing the unfinished {}", dir.display()))?;
        }
        tracing::info!(protocol = %options.protocol, per_panorama = options.per_panorama, "rendering training queries");
        write_query_set(sources, options, &dir)?;
        std::fs::write(&done, b"")?;
    }
    eval::read_queries(&dir.join("queries.csv"))
}

/// A digest-friendly list of files: each path and its size in bytes, one a line.
fn files_key<'a>(paths: impl Iterator<Item = &'a Path>) -> anyhow::Result<String> {
    let mut key = String::new();
    for path in paths {
        let len = std::fs::metadata(path).with_context(|| format!("reading {}", path.display()))?.len();
        key += &format!("{}\t{len}\n", path.display());
    }
    Ok(key)
}

/// Reads `{stem}-DIGEST.safetensors` if it was written for `key`, else builds, writes and returns it.
fn cached(
    stem: &Path,
    key: &str,
    dim: usize,
    build: impl FnOnce() -> anyhow::Result<Vec<f32>>,
) -> anyhow::Result<Vec<f32>> {
    let digest = crate::sha256::hex(key.as_bytes())?;
    let path = PathBuf::from(format!("{}-{}.safetensors", stem.display(), &digest[..16]));
    if let Ok(bytes) = std::fs::read(&path) {
        match read_cache(&bytes, key, dim) {
            Ok(values) => {
                tracing::info!(cache = %path.display(), "descriptors read from the cache");
                return Ok(values);
            }
            Err(err) => tracing::warn!(cache = %path.display(), "rebuilding the cache: {err:#}"),
        }
    }
    let values = build()?;
    let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    let view = TensorView::new(Dtype::F32, vec![values.len() / dim.max(1), dim], &bytes)?;
    let metadata = std::collections::HashMap::from([("panoloc".to_string(), key.to_string())]);
    let file = safetensors::serialize([("descriptors", view)], Some(metadata))?;
    crate::durable::write_atomic(&path, |f| Ok(std::io::Write::write_all(f, &file)?))?;
    Ok(values)
}

fn read_cache(bytes: &[u8], key: &str, dim: usize) -> anyhow::Result<Vec<f32>> {
    let (_, metadata) = SafeTensors::read_metadata(bytes)?;
    if metadata.metadata().as_ref().and_then(|m| m.get("panoloc")).map(String::as_str) != Some(key) {
        bail!("written for other inputs");
    }
    let tensors = SafeTensors::deserialize(bytes)?;
    let view = tensors.tensor("descriptors")?;
    if view.dtype() != Dtype::F32 || view.shape().get(1) != Some(&dim) {
        bail!("not f32 rows of {dim}");
    }
    Ok(view.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cache_is_read_back_for_its_key_and_rebuilt_for_another() {
        let dir = tempfile::tempdir().unwrap();
        let stem = dir.path().join("windows");
        let first = cached(&stem, "a", 2, || Ok(vec![1.0, 2.0, 3.0, 4.0])).unwrap();
        let again = cached(&stem, "a", 2, || panic!("the cache must be read, not rebuilt")).unwrap();
        assert_eq!(first, again);
        let other = cached(&stem, "b", 2, || Ok(vec![5.0, 6.0])).unwrap();
        assert_eq!(other, vec![5.0, 6.0]);
    }
}
