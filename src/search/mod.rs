//! Search: from a query descriptor to the best panoramas, each with its best window.
//!
//! A panorama's score is its best window's similarity. The ANN path asks each segment's graph for
//! its top-K windows, takes every live panorama they belong to as a candidate, re-scores all of the
//! candidates' windows exactly from the mmapped rows, and keeps the top N. The head (unsealed
//! windows) is always scored exactly. `exact` scores every window, for evaluation. A GPS prior
//! scores every window of the panoramas inside its radius exactly, so it cannot lose recall there.

pub mod confidence;

use std::sync::Arc;
use std::time::Instant;

use anyhow::ensure;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::encoder::Descriptor;
use crate::gallery::{PanoramaRecord, StoreView};
use crate::geo;
use crate::windows::Window;

/// Restrict the search to panoramas within `radius_m` of a position.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GpsPrior {
    pub lat: f64,
    pub lon: f64,
    pub radius_m: f64,
}

impl GpsPrior {
    /// The widest prior accepted. A phone's fix is off by metres, a coarse network fix by a few
    /// kilometres; a wider radius is no prior, and every panorama inside one is scored window by
    /// window (a country's worth would be a full scan).
    pub const MAX_RADIUS_M: f64 = 50_000.0;

    /// Refuses a prior outside the globe or with a radius outside (0, [`Self::MAX_RADIUS_M`]].
    pub fn validate(&self) -> anyhow::Result<()> {
        ensure!(
            (-90.0..=90.0).contains(&self.lat) && (-180.0..=180.0).contains(&self.lon),
            "a GPS prior needs lat in [-90, 90] and lon in [-180, 180], got {}, {}",
            self.lat,
            self.lon
        );
        ensure!(
            self.radius_m.is_finite() && self.radius_m > 0.0 && self.radius_m <= Self::MAX_RADIUS_M,
            "radius_m must be a positive number of metres, at most {} (a wider radius is no prior: leave the prior out), got {}",
            Self::MAX_RADIUS_M,
            self.radius_m
        );
        Ok(())
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SearchParams {
    pub top_n: usize,
    /// Windows asked of each segment's graph.
    pub ann_k: usize,
    /// HNSW search breadth.
    pub ef: usize,
    /// Brute force over every window instead of the graphs.
    pub exact: bool,
    pub prior: Option<GpsPrior>,
}

impl Default for SearchParams {
    fn default() -> Self {
        Self { top_n: 5, ann_k: 100, ef: 400, exact: false, prior: None }
    }
}

impl SearchParams {
    /// The most answers a caller may ask for (`top_n` of the API, `--top-n` of the CLI): the one
    /// bound both check, through [`SearchParams::checked_top_n`].
    pub const MAX_TOP_N: usize = 50;

    /// `top_n` if it is in 1..=[`Self::MAX_TOP_N`].
    pub fn checked_top_n(top_n: usize) -> anyhow::Result<usize> {
        ensure!((1..=Self::MAX_TOP_N).contains(&top_n), "top_n must be in 1..={}, got {top_n}", Self::MAX_TOP_N);
        Ok(top_n)
    }
}

/// One answer: a panorama, its score, and the window that scored it.
#[derive(Debug, Clone)]
pub struct Hit {
    pub panorama: Arc<PanoramaRecord>,
    pub score: f32,
    pub window: Window,
    /// The query's estimated centre yaw: the best window's yaw, refined between its neighbours.
    pub yaw_deg: f64,
    /// The score minus the best score of a candidate at another place (farther than
    /// [`OTHER_PLACE_M`] from this panorama, or either without a position), over every candidate
    /// the search scored, whatever `top_n` is; 0 when none is at another place. Confidence rests
    /// on it: a look-alike elsewhere lowers it, a neighbour of the same street does not.
    pub margin: f32,
}

/// How far apart two panoramas must be to count as different places for [`Hit::margin`]: the
/// evaluation's positive radius.
pub const OTHER_PLACE_M: f64 = 25.0;

/// Where a search spent its time, in milliseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct SearchTiming {
    pub ann: f64,
    pub rescore: f64,
    /// Panoramas whose windows were scored exactly.
    pub candidates: usize,
}

pub fn search(
    snapshot: &dyn StoreView,
    query: &Descriptor,
    params: &SearchParams,
) -> anyhow::Result<(Vec<Hit>, SearchTiming)> {
    snapshot.config().encoder.ensure_same(&query.encoder)?;
    ensure!(params.top_n > 0, "top_n must be at least 1");
    let q = query.values.as_slice();
    if let Some(dim) = snapshot.dim() {
        ensure!(q.len() == dim, "query has {} values; the gallery's descriptors have {dim}", q.len());
    }
    if let Some(p) = params.prior {
        p.validate()?;
    }
    let mut timing = SearchTiming::default();
    let start = Instant::now();
    let candidates: Vec<&Arc<PanoramaRecord>> = if let Some(prior) = params.prior {
        snapshot.panoramas_near((prior.lat, prior.lon), prior.radius_m)
    } else if params.exact {
        snapshot.panoramas().collect()
    } else {
        snapshot.candidates(q, params.ann_k, params.ef)?
    };
    timing.ann = start.elapsed().as_secs_f64() * 1e3;
    timing.candidates = candidates.len();

    let start = Instant::now();
    let all_scores = snapshot.window_scores(&candidates, q)?;
    let mut scored: Vec<(f32, usize, usize)> = all_scores
        .par_iter()
        .enumerate()
        .filter_map(|(c, scores)| {
            let (best, score) = scores.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1).then(b.0.cmp(&a.0)))?;
            Some((*score, best, c))
        })
        .collect();
    scored.sort_by(|a, b| b.0.total_cmp(&a.0).then(candidates[a.2].id.cmp(&candidates[b.2].id)));
    let ranked: Vec<(f32, &PanoramaRecord)> = scored.iter().map(|s| (s.0, candidates[s.2].as_ref())).collect();
    let plan = &snapshot.config().windows;
    let stride = 360.0 / f64::from(plan.count);
    let hits = scored
        .iter()
        .take(params.top_n)
        .map(|&(score, best, c)| {
            let panorama = candidates[c];
            let windows = snapshot.windows_of(panorama)?;
            let window = *windows.get(best).ok_or_else(|| anyhow::anyhow!("window {best} not planned"))?;
            // Refine the yaw between the best window's neighbours in its own bank's ring.
            let bank = plan.bank_of(&window);
            let ring = windows.iter().position(|w| plan.bank_of(w) == bank).unwrap_or(0);
            let ring_len = windows[ring..].iter().take_while(|w| plan.bank_of(w) == bank).count();
            let ring_scores = &all_scores[c][ring..ring + ring_len];
            let offset = peak_offset(ring_scores, best - ring, snapshot.windows_wrap(panorama));
            let yaw_deg = (window.yaw_deg + offset * stride).rem_euclid(360.0);
            let margin = margin_over_other_places(score, panorama, &ranked);
            Ok(Hit { panorama: Arc::clone(panorama), score, window, yaw_deg, margin })
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    timing.rescore = start.elapsed().as_secs_f64() * 1e3;
    Ok((hits, timing))
}

/// `score` minus the best of `ranked` (score order) that stands at another place than `panorama`.
pub fn margin_over_other_places(score: f32, panorama: &PanoramaRecord, ranked: &[(f32, &PanoramaRecord)]) -> f32 {
    let elsewhere = |other: &PanoramaRecord| {
        other.id != panorama.id
            && match (panorama.position, other.position) {
                (Some(a), Some(b)) => geo::haversine_m(a, b) > OTHER_PLACE_M,
                _ => true,
            }
    };
    ranked.iter().find(|(_, other)| elsewhere(other)).map_or(0.0, |&(best, _)| score - best)
}

/// Where the score peak sits between window `best` and its neighbours, in strides (-0.5..=0.5):
/// the vertex of the parabola through the three scores. Neighbours wrap around the seam only
/// when the windows go all the way round (`wraps`); at an open end the best window stands alone.
fn peak_offset(scores: &[f32], best: usize, wraps: bool) -> f64 {
    let n = scores.len();
    if n < 3 || (!wraps && (best == 0 || best == n - 1)) {
        return 0.0;
    }
    let (left, right) = ((best + n - 1) % n, (best + 1) % n);
    let (l, c, r) = (f64::from(scores[left]), f64::from(scores[best]), f64::from(scores[right]));
    let curvature = l - 2.0 * c + r;
    if curvature >= -1e-12 {
        return 0.0;
    }
    (0.5 * (l - r) / curvature).clamp(-0.5, 0.5)
}

/// The compass bearing a window looks along: the panorama's heading plus the window's offset from
/// the centre column, which is yaw `span_deg / 2` in a panorama covering `span_deg` (180° in a
/// full one). None when the panorama's heading is unknown.
pub fn compass_heading(panorama_heading_deg: Option<f64>, span_deg: f64, yaw_deg: f64) -> Option<f64> {
    panorama_heading_deg.map(|h| (h + yaw_deg - span_deg / 2.0).rem_euclid(360.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_peak_is_refined_between_neighbours() {
        // A symmetric peak stays put; a higher right neighbour pulls it right; the seam wraps.
        assert_eq!(peak_offset(&[0.1, 0.5, 0.9, 0.5], 2, true), 0.0);
        let right = peak_offset(&[0.1, 0.5, 0.9, 0.8], 2, true);
        assert!(right > 0.2 && right <= 0.5, "{right}");
        let wrapped = peak_offset(&[0.9, 0.2, 0.3, 0.8], 0, true);
        assert!(wrapped < -0.2, "{wrapped}");
        assert_eq!(peak_offset(&[0.9, 0.2, 0.3, 0.8], 0, false), 0.0, "an open end has no left neighbour");
        assert_eq!(peak_offset(&[0.1, 0.5, 0.9, 0.8], 2, false), right, "inside, wrapping does not matter");
        assert_eq!(peak_offset(&[0.9, 0.1], 0, true), 0.0);
    }

    #[test]
    fn compass_heading_follows_the_convention() {
        assert_eq!(compass_heading(None, 360.0, 90.0), None);
        assert_eq!(compass_heading(Some(0.0), 360.0, 180.0), Some(0.0));
        assert_eq!(compass_heading(Some(10.0), 360.0, 90.0), Some(280.0));
        assert_eq!(compass_heading(Some(350.0), 360.0, 270.0), Some(80.0));
        // A 120° panorama's centre column is yaw 60°.
        assert_eq!(compass_heading(Some(90.0), 120.0, 60.0), Some(90.0));
        assert_eq!(compass_heading(Some(90.0), 120.0, 0.0), Some(30.0));
    }
}
