//! Samples for the pinned tables that are fitted on gallery windows (VLAD vocabularies, PCA
//! whitening): panoramas are decoded and cut into windows exactly as `index` does, then encoded.

use anyhow::Context;
use rayon::prelude::*;

use super::SourcePanorama;
use crate::encoder::whiten::{self, WhiteningInfo};
use crate::encoder::{Encoder, Features, preprocess};
use crate::rng::Rng;
use crate::windows::WindowConfig;

/// Decodes a panorama and renders its windows as the indexer does.
pub fn windows_of(source: &SourcePanorama, windows: &WindowConfig) -> anyhow::Result<Vec<image::RgbImage>> {
    let panorama = preprocess::open_image(&source.path, preprocess::DEFAULT_MAX_PIXELS)
        .with_context(|| format!("decoding {}", source.path.display()))?;
    Ok(windows.render_covering(&panorama, source.meta.coverage)?.1)
}

/// Up to `per_window` patch features [n * dim] of every window of every panorama, drawn without
/// replacement by a generator seeded with `seed` (the same inputs give the same sample).
pub fn sample_patch_features(
    encoder: &Encoder,
    windows: &WindowConfig,
    sources: &[SourcePanorama],
    per_window: usize,
    seed: u64,
) -> anyhow::Result<(Vec<f32>, usize)> {
    let mut rng = Rng::new(seed);
    let mut sample = Vec::new();
    let mut dim = 0;
    for (i, source) in sources.iter().enumerate() {
        let crops = windows_of(source, windows)?;
        let batch = encoder.config().preprocess.batch(&crops, encoder.device())?;
        let Features::Tokens { patches, .. } = encoder.features(&batch)? else {
            anyhow::bail!("a vocabulary is fitted on transformer patch features");
        };
        let (images, positions, channels) = patches.dims3()?;
        dim = channels;
        let values = patches.flatten_all()?.to_vec1::<f32>()?;
        for image in values.chunks_exact(positions * channels).take(images) {
            // A partial Fisher-Yates shuffle picks `per_window` distinct positions.
            let mut order: Vec<usize> = (0..positions).collect();
            for j in 0..per_window.min(positions) {
                let pick = j + rng.below(positions - j);
                order.swap(j, pick);
                sample.extend_from_slice(&image[order[j] * channels..(order[j] + 1) * channels]);
            }
        }
        tracing::info!(panorama = i + 1, of = sources.len(), "sampled patch features");
    }
    Ok((sample, dim))
}

/// The descriptors [n * dim] of every window of every panorama, in order.
pub fn window_descriptors(
    encoder: &Encoder,
    windows: &WindowConfig,
    sources: &[SourcePanorama],
) -> anyhow::Result<Vec<f32>> {
    let mut out = Vec::new();
    for (i, source) in sources.iter().enumerate() {
        panorama_window_descriptors(encoder, windows, source)?.iter().for_each(|r| out.extend_from_slice(r));
        tracing::info!(panorama = i + 1, of = sources.len(), "encoded windows");
    }
    Ok(out)
}

/// The descriptor of each window of one panorama, in window order (what `index` would store).
pub fn panorama_window_descriptors(
    encoder: &Encoder,
    windows: &WindowConfig,
    source: &SourcePanorama,
) -> anyhow::Result<Vec<Vec<f32>>> {
    let crops = windows_of(source, windows)?;
    Ok(encoder.encode_images(&crops)?.into_par_iter().map(|d| d.values).collect())
}

/// A PCA(-whitening) to `dims` dimensions fitted on the descriptors of every window of `sources`,
/// as a table file's bytes (see [`crate::encoder::whiten`]). `encoder` must not whiten already.
/// Shared by `vocab whiten` (on a training split) and `index --reduce` (on a new gallery's first
/// panoramas), so the two fit the same way.
pub fn fit_whitening(
    encoder: &Encoder,
    windows: &WindowConfig,
    sources: &[SourcePanorama],
    dims: usize,
    power: f64,
) -> anyhow::Result<Vec<u8>> {
    anyhow::ensure!(encoder.config().whiten.is_none(), "a whitening is fitted on unwhitened descriptors");
    let data = window_descriptors(encoder, windows, sources)?;
    let samples = data.len() / encoder.dim();
    let (mean, projection) = whiten::fit_pca(&data, encoder.dim(), dims, power)
        .with_context(|| format!("{samples} windows of {} panoramas to fit on", sources.len()))?;
    let info = WhiteningInfo {
        input: encoder.config().id().0,
        fitted_with: format!(
            "PCA to {dims} dimensions, power {power}; {samples} windows of {} panoramas, windows {windows:?}",
            sources.len(),
        ),
    };
    whiten::Whitening::to_bytes(&mean, &projection, &info)
}
