//! Re-ranking by local matches (issue 13): the top K panoramas of a search are re-scored by how
//! many patch features of the query and of the candidate's best window agree under one geometry.
//!
//! - Local features are the encoder's own patch features (for VLAD over DINOv2, block K's value
//!   facet), reduced by a pinned random projection ([`Projection`]) to [`LOCAL_DIM`] dimensions,
//!   L2-normalised per patch and, for storage, quantised to int8 ([`quantize`]).
//! - A candidate window is matched to the query by mutual nearest neighbours ([`mutual_nn`]) and
//!   the matches are verified by a RANSAC homography on the patch centres of the two grids
//!   ([`ransac_homography`]); its inliers are the window's verified matches.
//! - [`rerank`] re-orders the top K hits by `score + weight * inliers / patches` (the cosine plus
//!   the verified share of the query's patches); the hits below K keep their order.
//!
//! The windows' features are kept in the gallery's store, either one (`gallery::local`), in the
//! form [`codec`] writes; a gallery without them is searched without re-ranking.

pub mod codec;

use std::collections::HashMap;

use anyhow::{Context, ensure};
use image::RgbImage;
use rayon::prelude::*;
use serde::Serialize;

use crate::encoder::{Descriptor, Encoder, EncoderId, PatchFeatures};
use crate::gallery::{LocalFeatureView, PanoramaRecord};
use crate::rng::Rng;
use crate::search::Hit;

/// Dimensions of a stored patch feature.
pub const LOCAL_DIM: usize = 64;
/// The seed of the pinned projection (part of the sidecar's name: `rp64-s1`).
pub const PROJECTION_SEED: u64 = 1;

/// Unit patch features on a grid, row-major (`rows * cols` patches of `dim` values each).
#[derive(Debug, Clone, PartialEq)]
pub struct LocalFeatures {
    /// (rows, cols) of patches.
    pub grid: (usize, usize),
    pub dim: usize,
    pub values: Vec<f32>,
}

impl LocalFeatures {
    pub fn patches(&self) -> usize {
        self.grid.0 * self.grid.1
    }

    /// The centre of patch `i` in patch units: (x, y) = (column + 0.5, row + 0.5).
    pub fn centre(&self, i: usize) -> Point {
        let cols = self.grid.1;
        ((i % cols) as f64 + 0.5, (i / cols) as f64 + 0.5)
    }

    #[cfg(test)]
    fn row(&self, i: usize) -> &[f32] {
        &self.values[i * self.dim..(i + 1) * self.dim]
    }
}

/// A seeded random projection with orthonormal rows, `in_dim` to `out_dim`.
#[derive(Debug, Clone)]
pub struct Projection {
    pub in_dim: usize,
    pub out_dim: usize,
    /// Row-major [out_dim, in_dim].
    matrix: Vec<f32>,
}

impl Projection {
    /// Gaussian rows, orthonormalised by Gram-Schmidt in f64: the same seed gives the same matrix
    /// on every machine.
    pub fn seeded(in_dim: usize, out_dim: usize, seed: u64) -> Self {
        assert!(out_dim <= in_dim, "a projection cannot add dimensions");
        let mut rng = Rng::new(seed);
        let mut rows: Vec<Vec<f64>> = Vec::with_capacity(out_dim);
        while rows.len() < out_dim {
            let mut v: Vec<f64> = (0..in_dim).map(|_| rng.gaussian()).collect();
            for r in &rows {
                let d: f64 = v.iter().zip(r).map(|(a, b)| a * b).sum();
                v.iter_mut().zip(r).for_each(|(a, b)| *a -= d * b);
            }
            let norm = v.iter().map(|a| a * a).sum::<f64>().sqrt();
            if norm > 1e-6 {
                rows.push(v.into_iter().map(|a| a / norm).collect());
            }
        }
        let matrix = rows.into_iter().flatten().map(|a| a as f32).collect();
        Self { in_dim, out_dim, matrix }
    }

    /// The pinned projection of `in_dim`-d patch features.
    pub fn pinned(in_dim: usize) -> Self {
        Self::seeded(in_dim, LOCAL_DIM.min(in_dim), PROJECTION_SEED)
    }

    /// Projects `patches` ([n, in_dim] row-major, one image) and L2-normalises each row.
    pub fn apply(&self, patches: &[f32], grid: (usize, usize)) -> LocalFeatures {
        let n = grid.0 * grid.1;
        assert_eq!(patches.len(), n * self.in_dim, "patches do not fill the grid");
        let mut values = vec![0f32; n * self.out_dim];
        values.par_chunks_mut(self.out_dim).zip(patches.par_chunks(self.in_dim)).for_each(|(out, x)| {
            for (o, w) in out.iter_mut().zip(self.matrix.chunks(self.in_dim)) {
                *o = w.iter().zip(x).map(|(a, b)| a * b).sum();
            }
            normalise(out);
        });
        LocalFeatures { grid, dim: self.out_dim, values }
    }
}

fn normalise(v: &mut [f32]) {
    let norm = v.iter().map(|a| a * a).sum::<f32>().sqrt();
    if norm > 1e-12 {
        v.iter_mut().for_each(|a| *a /= norm);
    }
}

/// Unit features to int8 (x 127, rounded): one byte a dimension.
pub fn quantize(features: &LocalFeatures) -> Vec<i8> {
    features.values.iter().map(|&x| (x * 127.0).round().clamp(-127.0, 127.0) as i8).collect()
}

/// The inverse of [`quantize`], re-normalised per patch.
pub fn dequantize(bytes: &[i8], grid: (usize, usize), dim: usize) -> LocalFeatures {
    let mut values: Vec<f32> = bytes.iter().map(|&b| f32::from(b) / 127.0).collect();
    values.chunks_mut(dim.max(1)).for_each(normalise);
    LocalFeatures { grid, dim, values }
}

/// A mutual nearest neighbour: patch `a` of the first image and patch `b` of the second.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Match {
    pub a: usize,
    pub b: usize,
    pub similarity: f32,
}

/// Pairs of patches that are each other's nearest neighbour (by cosine), with a similarity of at
/// least `min_similarity`.
pub fn mutual_nn(a: &LocalFeatures, b: &LocalFeatures, min_similarity: f32) -> Vec<Match> {
    assert_eq!(a.dim, b.dim, "features of different dimensions");
    let (n, m) = (a.patches(), b.patches());
    if n == 0 || m == 0 {
        return Vec::new();
    }
    let sims = similarities(a, b);
    let mut best_b = vec![(0usize, f32::NEG_INFINITY); n];
    let mut best_a = vec![(0usize, f32::NEG_INFINITY); m];
    for i in 0..n {
        for (j, &s) in sims[i * m..(i + 1) * m].iter().enumerate() {
            if s > best_b[i].1 {
                best_b[i] = (j, s);
            }
            if s > best_a[j].1 {
                best_a[j] = (i, s);
            }
        }
    }
    best_b
        .iter()
        .enumerate()
        .filter(|&(i, &(j, s))| best_a[j].0 == i && s >= min_similarity)
        .map(|(i, &(j, s))| Match { a: i, b: j, similarity: s })
        .collect()
}

/// The [n, m] cosine matrix of two feature sets (gemm, one thread: callers run one per candidate).
fn similarities(a: &LocalFeatures, b: &LocalFeatures) -> Vec<f32> {
    let (n, m, k) = (a.patches(), b.patches(), a.dim);
    let mut out = vec![0f32; n * m];
    // SAFETY: out is [n, m] row-major (row stride m, column stride 1); a is [n, k] (row stride k);
    // b read as [k, m] through its rows (b's [m, k] with strides swapped); all in bounds, no overlap.
    unsafe {
        gemm::gemm(
            n,
            m,
            k,
            out.as_mut_ptr(),
            1,
            m as isize,
            false,
            a.values.as_ptr(),
            1,
            k as isize,
            b.values.as_ptr(),
            k as isize,
            1,
            0.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
    out
}

/// A position in patch units, (x, y).
pub type Point = (f64, f64);
/// A point of the first image and where it lies in the second.
pub type Correspondence = (Point, Point);

/// A 3x3 homography, row-major, mapping (x, y, 1) of the first image to the second.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Homography(pub [f64; 9]);

impl Homography {
    pub fn apply(&self, (x, y): Point) -> Option<Point> {
        let h = &self.0;
        let w = h[6] * x + h[7] * y + h[8];
        if w.abs() < 1e-9 {
            return None;
        }
        Some(((h[0] * x + h[1] * y + h[2]) / w, (h[3] * x + h[4] * y + h[5]) / w))
    }

    /// The homography through four correspondences (h33 = 1), None when they are degenerate.
    pub fn from_four(pairs: &[Correspondence; 4]) -> Option<Self> {
        let mut a = [[0f64; 9]; 8];
        for (k, &((x, y), (u, v))) in pairs.iter().enumerate() {
            a[2 * k] = [x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y, u];
            a[2 * k + 1] = [0.0, 0.0, 0.0, x, y, 1.0, -v * x, -v * y, v];
        }
        let h = solve8(a)?;
        Some(Self([h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], 1.0]))
    }

    /// Whether the map keeps orientation near `p` (no mirror, no fold): photos and windows of one
    /// scene are never mirror images of each other.
    fn preserves_orientation(&self) -> bool {
        let h = &self.0;
        h[0] * h[4] - h[1] * h[3] > 1e-6
    }
}

/// Gaussian elimination with partial pivoting of an 8x8 system given as [A | b] rows.
fn solve8(mut a: [[f64; 9]; 8]) -> Option<[f64; 8]> {
    for col in 0..8 {
        let pivot = (col..8).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        if a[pivot][col].abs() < 1e-9 {
            return None;
        }
        a.swap(col, pivot);
        let pivot_row = a[col];
        for (row, r) in a.iter_mut().enumerate() {
            let f = r[col] / pivot_row[col];
            if row != col && f != 0.0 {
                r.iter_mut().zip(pivot_row).skip(col).for_each(|(x, p)| *x -= f * p);
            }
        }
    }
    let mut x = [0f64; 8];
    for (i, xi) in x.iter_mut().enumerate() {
        *xi = a[i][8] / a[i][i];
    }
    Some(x)
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RansacParams {
    pub iterations: usize,
    /// Reprojection error of an inlier, in patch units.
    pub threshold: f64,
    pub seed: u64,
}

impl Default for RansacParams {
    fn default() -> Self {
        Self { iterations: 200, threshold: 1.5, seed: 0 }
    }
}

/// The homography with the most inliers among `iterations` random minimal samples of `pairs`,
/// and which pairs are its inliers. None when no sample gives a proper homography (fewer than
/// four pairs, or all degenerate).
pub fn ransac_homography(pairs: &[Correspondence], params: &RansacParams) -> Option<(Homography, Vec<bool>)> {
    let n = pairs.len();
    if n < 4 {
        return None;
    }
    let mut rng = Rng::new(params.seed);
    let t2 = params.threshold * params.threshold;
    let inliers_of = |h: &Homography| -> Vec<bool> {
        pairs
            .iter()
            .map(|&(p, q)| h.apply(p).is_some_and(|(x, y)| (x - q.0).powi(2) + (y - q.1).powi(2) <= t2))
            .collect()
    };
    let mut best: Option<(Homography, Vec<bool>, usize)> = None;
    for _ in 0..params.iterations {
        let mut idx = [0usize; 4];
        for k in 0..4 {
            loop {
                let i = rng.below(n);
                if !idx[..k].contains(&i) {
                    idx[k] = i;
                    break;
                }
            }
        }
        let Some(h) = Homography::from_four(&idx.map(|i| pairs[i])) else { continue };
        if !h.preserves_orientation() {
            continue;
        }
        let inliers = inliers_of(&h);
        let count = inliers.iter().filter(|&&b| b).count();
        if best.as_ref().is_none_or(|b| count > b.2) {
            best = Some((h, inliers, count));
        }
    }
    best.map(|(h, inliers, _)| (h, inliers))
}

/// How one candidate window fared against the query.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Verification {
    /// Mutual nearest neighbours.
    pub matches: usize,
    /// Those the best homography explains.
    pub inliers: usize,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RerankParams {
    /// Hits re-scored (the top K of the global ranking); 0 turns re-ranking off.
    pub k: usize,
    /// Weight of the verified share of the query's patches added to the cosine.
    pub weight: f32,
    /// Mutual neighbours below this cosine are not matches.
    pub min_similarity: f32,
    pub ransac: RansacParams,
}

impl RerankParams {
    /// The default of `--rerank`: the K the odd split measured best (docs/RESULTS.md, "Re-ranking
    /// by local matches"), for which the default configuration has a built-in calibration.
    pub const DEFAULT_K: usize = Self::MEASURED_K;
    /// The K and weight the odd split measured best.
    pub const MEASURED_K: usize = 20;
    pub const DEFAULT_WEIGHT: f32 = 1.5;

    pub fn off() -> Self {
        Self::with_k(0)
    }

    /// The ranking these parameters produce, as a calibration names it (`search::confidence::key`):
    /// K and the weight change the rank scores' scale.
    pub fn ranking(&self) -> String {
        format!("rerank k={} w={}", self.k, self.weight)
    }

    pub fn with_k(k: usize) -> Self {
        Self { k, weight: Self::DEFAULT_WEIGHT, min_similarity: 0.0, ransac: RansacParams::default() }
    }
}

impl Default for RerankParams {
    /// The measured best, for callers that ask for re-ranking.
    fn default() -> Self {
        Self::with_k(Self::MEASURED_K)
    }
}

/// Matches and verifies one window against the query.
pub fn verify(query: &LocalFeatures, window: &LocalFeatures, params: &RerankParams) -> Verification {
    let matches = mutual_nn(query, window, params.min_similarity);
    let pairs: Vec<_> = matches.iter().map(|m| (query.centre(m.a), window.centre(m.b))).collect();
    let inliers =
        ransac_homography(&pairs, &params.ransac).map_or(0, |(_, inliers)| inliers.iter().filter(|&&b| b).count());
    Verification { matches: matches.len(), inliers }
}

/// A hit after re-ranking: its place in the new order and what verification found.
#[derive(Debug, Clone)]
pub struct Reranked {
    pub hit: Hit,
    /// What the order follows: the cosine plus the weighted verified share; the cosine for hits
    /// that were not re-scored.
    pub rank_score: f32,
    /// None when the hit was below K or its window has no stored features.
    pub verification: Option<Verification>,
}

/// Re-orders the first `params.k` of `hits` (ranked by cosine) by `score + weight * inliers /
/// query patches`, keeping the rest after them in their order. `window_features` gives a hit's
/// best window's features (None: not stored, it keeps its cosine and so falls behind verified
/// hits of the same cosine). The candidates are verified in parallel.
pub fn rerank(
    hits: Vec<Hit>,
    query: &LocalFeatures,
    window_features: impl Fn(&Hit) -> Option<LocalFeatures> + Sync,
    params: &RerankParams,
) -> Vec<Reranked> {
    let k = params.k.min(hits.len());
    let patches = query.patches().max(1) as f32;
    let mut out: Vec<Reranked> = hits
        .into_par_iter()
        .enumerate()
        .map(|(i, hit)| {
            let verification = (i < k).then(|| window_features(&hit)).flatten().map(|w| verify(query, &w, params));
            let bonus = verification.map_or(0.0, |v| params.weight * v.inliers as f32 / patches);
            Reranked { rank_score: hit.score + bonus, hit, verification }
        })
        .collect();
    // Stable on ties: equal scores keep the global order.
    out[..k].sort_by(|a, b| b.rank_score.total_cmp(&a.rank_score));
    out
}

/// Re-ranking as `localize` and `eval` run it: the gallery's local-features codec and the parameters.
#[derive(Debug, Clone)]
pub struct Reranker {
    pub codec: codec::LocalCodec,
    pub params: RerankParams,
}

impl Reranker {
    /// The re-ranker of a gallery, from one of its views; None when `params.k` is 0 or the gallery
    /// keeps no local features (then search runs as before). Refuses features of another encoder.
    pub fn for_view(
        view: &dyn LocalFeatureView,
        encoder: &EncoderId,
        params: RerankParams,
    ) -> anyhow::Result<Option<Self>> {
        if params.k == 0 {
            return Ok(None);
        }
        let Some(layout) = view.local_layout() else {
            tracing::info!("the gallery keeps no local features: re-ranking is off");
            return Ok(None);
        };
        Ok(Some(Self { codec: codec::LocalCodec::for_layout(layout, encoder)?, params }))
    }

    /// The ranking it produces, as a calibration names it ([`RerankParams::ranking`]).
    pub fn ranking(&self) -> String {
        self.params.ranking()
    }

    /// How many hits the search should return for `top_n` answers.
    pub fn candidates(&self, top_n: usize) -> usize {
        top_n.max(self.params.k)
    }

    /// The query's local features from the first image of `patches`.
    pub fn query_features(&self, patches: &PatchFeatures) -> anyhow::Result<LocalFeatures> {
        let layout = self.codec.layout();
        let first = patches.images.first().context("no query patches")?;
        ensure!(patches.dim == layout.in_dim, "query patches are {}-d, the gallery's {}-d", patches.dim, layout.in_dim);
        Ok(self.codec.projection().apply(first, patches.grid))
    }

    /// Re-ranks `hits` (as search ranked them) against the query's features, reading the top K
    /// candidates' best windows from `view` in one call. Unreadable features are logged, and
    /// those hits keep their cosine.
    pub fn rerank(&self, view: &dyn LocalFeatureView, hits: Vec<Hit>, query: &LocalFeatures) -> Vec<Reranked> {
        let k = self.params.k.min(hits.len());
        let wanted: Vec<(&PanoramaRecord, u32)> = hits[..k].iter().map(|h| (&*h.panorama, h.window.index)).collect();
        let features: HashMap<(i64, u32), LocalFeatures> = match view.local_windows(&wanted) {
            Ok(found) => wanted
                .iter()
                .zip(found)
                .filter_map(|(&(p, index), values)| Some(((p.id, index), self.codec.decode_window(&values?))))
                .collect(),
            Err(err) => {
                tracing::warn!(error = %format!("{err:#}"), "local features unreadable: not re-ranked");
                HashMap::new()
            }
        };
        drop(wanted);
        rerank(hits, query, |h| features.get(&(h.panorama.id, h.window.index)).cloned(), &self.params)
    }
}

/// Hits as they are, for a search without re-ranking.
pub fn unranked(hits: Vec<Hit>) -> Vec<Reranked> {
    hits.into_iter().map(|hit| Reranked { rank_score: hit.score, hit, verification: None }).collect()
}

/// Encodes `photo` for search and, with a re-ranker, its local features too.
pub fn encode_query(
    encoder: &Encoder,
    photo: &RgbImage,
    reranker: Option<&Reranker>,
) -> anyhow::Result<(Descriptor, Option<LocalFeatures>)> {
    let images = std::slice::from_ref(photo);
    let Some(reranker) = reranker else {
        return Ok((encoder.encode_images(images)?.pop().context("one image, one descriptor")?, None));
    };
    let (mut descriptors, patches) = encoder.encode_images_with_patches(images)?;
    let descriptor = descriptors.pop().context("one image, one descriptor")?;
    let patches = patches.context("re-ranking needs a transformer's patch features")?;
    Ok((descriptor, Some(reranker.query_features(&patches)?)))
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use crate::gallery::PanoramaRecord;
    use crate::windows::{PixelBox, Window};

    fn random_features(grid: (usize, usize), dim: usize, seed: u64) -> LocalFeatures {
        let mut rng = Rng::new(seed);
        let mut values: Vec<f32> = (0..grid.0 * grid.1 * dim).map(|_| rng.gaussian() as f32).collect();
        values.chunks_mut(dim).for_each(normalise);
        LocalFeatures { grid, dim, values }
    }

    /// `source` seen through a map of patch positions: patch (r, c) of the result is the patch
    /// `at(r, c)` of the source (or a fresh random one where it gives None), plus a little noise.
    fn remap(
        source: &LocalFeatures,
        at: impl Fn(usize, usize) -> Option<(usize, usize)>,
        noise: f32,
        seed: u64,
    ) -> LocalFeatures {
        let (rows, cols) = source.grid;
        let fresh = random_features(source.grid, source.dim, seed);
        let mut rng = Rng::new(seed + 1);
        let mut values = Vec::with_capacity(source.values.len());
        for r in 0..rows {
            for c in 0..cols {
                let mut v: Vec<f32> = match at(r, c) {
                    Some((sr, sc)) => source.row(sr * cols + sc).to_vec(),
                    None => fresh.row(r * cols + c).to_vec(),
                };
                v.iter_mut().for_each(|x| *x += noise * rng.gaussian() as f32);
                normalise(&mut v);
                values.extend(v);
            }
        }
        LocalFeatures { grid: source.grid, dim: source.dim, values }
    }

    #[test]
    fn the_default_ranking_has_a_builtin_calibration() {
        // `--rerank` on by default needs a confidence fitted on its rank scores, or answers would
        // carry none.
        let params = RerankParams::with_k(RerankParams::DEFAULT_K);
        assert_eq!(params.ranking(), "rerank k=20 w=1.5");
        let encoder = crate::encoder::EncoderConfig::product_default();
        let windows = crate::windows::WindowConfig::product_default(224, 224);
        let config =
            crate::gallery::GalleryConfig { encoder: encoder.id(), windows, dtype: crate::gallery::Dtype::F32 };
        let key = crate::search::confidence::key(&config, Some(&params.ranking()));
        let fit = crate::search::confidence::builtin(&key).expect("a built-in fit for the re-ranked default");
        assert!(fit.fitted_for.ends_with(" rerank k=20 w=1.5"));
        // Another K or weight is another scale: no fit applies.
        let other = RerankParams { weight: 2.0, ..params };
        assert!(
            crate::search::confidence::builtin(&crate::search::confidence::key(&config, Some(&other.ranking())))
                .is_none()
        );
    }

    #[test]
    fn mutual_nn_keeps_only_pairs_that_choose_each_other() {
        let a = random_features((4, 4), 16, 1);
        // b holds a's patches 0..8 in reverse order and 8 unrelated patches.
        let b = remap(&a, |r, c| (r < 2).then(|| (1 - r, 3 - c)), 0.0, 7);
        let matches = mutual_nn(&a, &b, 0.5);
        let mut pairs: Vec<(usize, usize)> = matches.iter().map(|m| (m.a, m.b)).collect();
        pairs.sort_unstable();
        assert_eq!(pairs, (0..8).map(|i| (i, 7 - i)).collect::<Vec<_>>());
        assert!(matches.iter().all(|m| (m.similarity - 1.0).abs() < 1e-5));
        // Two patches of b equal to one of a: only one can be mutual.
        let twice = remap(&a, |_, _| Some((0, 0)), 0.0, 3);
        assert_eq!(mutual_nn(&a, &twice, 0.5).len(), 1);
    }

    #[test]
    fn ransac_finds_the_planted_homography_among_outliers() {
        let truth = Homography([1.1, 0.05, 2.0, -0.03, 0.95, -1.0, 0.002, -0.001, 1.0]);
        let mut rng = Rng::new(5);
        let mut pairs = Vec::new();
        let mut planted = Vec::new();
        for i in 0..60 {
            let p = (rng.uniform(0.0, 16.0), rng.uniform(0.0, 16.0));
            if i % 3 == 0 {
                pairs.push((p, (rng.uniform(0.0, 16.0), rng.uniform(0.0, 16.0))));
                planted.push(false);
            } else {
                let q = truth.apply(p).unwrap();
                pairs.push((p, (q.0 + rng.uniform(-0.2, 0.2), q.1 + rng.uniform(-0.2, 0.2))));
                planted.push(true);
            }
        }
        let (h, inliers) = ransac_homography(&pairs, &RansacParams::default()).expect("a homography");
        let found = inliers.iter().filter(|&&b| b).count();
        assert!(found >= 40, "found {found} of 40 planted inliers");
        let false_inliers = inliers.iter().zip(&planted).filter(|&(&i, &p)| i && !p).count();
        assert!(false_inliers <= 2, "{false_inliers} outliers taken for inliers");
        let q = h.apply((8.0, 8.0)).unwrap();
        let t = truth.apply((8.0, 8.0)).unwrap();
        assert!((q.0 - t.0).abs() < 0.5 && (q.1 - t.1).abs() < 0.5, "{q:?} against {t:?}");
        // Pure noise: no large consensus.
        let noise: Vec<_> = (0..60)
            .map(|_| {
                let p = (rng.uniform(0.0, 16.0), rng.uniform(0.0, 16.0));
                (p, (rng.uniform(0.0, 16.0), rng.uniform(0.0, 16.0)))
            })
            .collect();
        let (_, inliers) = ransac_homography(&noise, &RansacParams::default()).unwrap();
        assert!(inliers.iter().filter(|&&b| b).count() < 12);
        assert!(ransac_homography(&pairs[..3], &RansacParams::default()).is_none(), "four pairs at least");
    }

    #[test]
    fn quantised_features_keep_their_neighbours() {
        let a = random_features((16, 16), 384, 11);
        let projection = Projection::pinned(384);
        assert_eq!(projection.out_dim, LOCAL_DIM);
        let flat = a.values.clone();
        let p = projection.apply(&flat, (16, 16));
        let q = dequantize(&quantize(&p), p.grid, p.dim);
        assert_eq!(mutual_nn(&p, &q, 0.9).len(), 256, "each patch still finds itself");
        assert_eq!(Projection::pinned(384).matrix, projection.matrix, "the projection is pinned by its seed");
    }

    fn hit(id: i64, score: f32) -> Hit {
        let panorama = PanoramaRecord {
            id,
            external_id: None,
            position: None,
            heading_deg: None,
            captured_at: None,
            width: 2048,
            height: 1024,
            image_sha256: format!("{id:064}"),
            image_path: String::new(),
            coverage: None,
            created_at: String::new(),
            updated_at: String::new(),
            windows: crate::gallery::WindowSpan::Head { count: 1 },
        };
        let window = Window {
            index: 0,
            yaw_deg: 180.0,
            fov_deg: 60.0,
            pitch_deg: 0.0,
            bbox: PixelBox { x: 0, y: 0, width: 1, height: 1 },
        };
        Hit { panorama: Arc::new(panorama), score, window, yaw_deg: 180.0, margin: 0.0 }
    }

    #[test]
    fn reranking_promotes_a_planted_true_match_over_a_look_alike() {
        let query = random_features((16, 16), LOCAL_DIM, 21);
        // The true match: the query's scene shifted by (2, 1) patches (a homography), a third of
        // it new, with noise.
        let truth = remap(&query, |r, c| (r >= 1 && (2..12).contains(&c)).then(|| (r - 1, c - 2)), 0.3, 30);
        // The look-alike: the same patches, so as many look alike, but scattered at random.
        let mut order: Vec<usize> = (0..256).collect();
        let mut rng = Rng::new(9);
        for i in (1..order.len()).rev() {
            order.swap(i, rng.below(i + 1));
        }
        let look_alike = remap(&query, |r, c| Some((order[r * 16 + c] / 16, order[r * 16 + c] % 16)), 0.3, 40);
        let features = |h: &Hit| Some(if h.panorama.id == 1 { look_alike.clone() } else { truth.clone() });
        let hits = vec![hit(1, 0.50), hit(3, 0.45), hit(2, 0.40)];
        let params = RerankParams { weight: 1.0, ..RerankParams::with_k(3) };
        let out = rerank(hits.clone(), &query, |h| if h.panorama.id == 3 { None } else { features(h) }, &params);
        let order: Vec<i64> = out.iter().map(|r| r.hit.panorama.id).collect();
        assert_eq!(order, [2, 1, 3], "the geometric match comes first");
        let (t, l) = (out[0].verification.unwrap(), out[1].verification.unwrap());
        assert!(t.inliers > 100 && l.inliers < 30, "inliers: true {t:?}, look-alike {l:?}");
        assert!(l.matches > 100, "the look-alike's patches do match: {l:?}");
        assert!(out[2].verification.is_none(), "no stored features, no verification");
        // K = 1 only re-scores the first: the order stays.
        let out = rerank(hits, &query, features, &RerankParams { weight: 1.0, ..RerankParams::with_k(1) });
        assert_eq!(out.iter().map(|r| r.hit.panorama.id).collect::<Vec<_>>(), [1, 3, 2]);
    }
}
