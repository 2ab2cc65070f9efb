//! Localization: a photo in, the ranked panoramas with their best windows out.
//!
//! This is the one place that turns search hits into the answer both `panoloc localize --json`
//! and `POST /v1/localize` return, so the two cannot drift apart.

use std::collections::HashSet;
use std::time::Instant;

use image::RgbImage;
use serde::Serialize;

use crate::encoder::Encoder;
use crate::gallery::{PanoramaRecord, Store, StoreView};
use crate::photo_exif::{PhotoExif, PhotoInfo};
use crate::rerank::{self, Reranked, Reranker};
use crate::search::confidence::{self, Calibration};
use crate::search::{self, SearchParams};
use crate::windows::PixelBox;

#[derive(Debug, Clone, Serialize)]
pub struct LocalizeResponse {
    pub results: Vec<LocalizeResult>,
    /// The photo's upright size and what its EXIF says of its lens (its FoV beside the window's).
    pub photo: PhotoInfo,
    pub timing_ms: Timing,
    pub encoder: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct LocalizeResult {
    pub rank: usize,
    pub panorama_id: i64,
    pub external_id: Option<String>,
    pub lat: Option<f64>,
    pub lon: Option<f64>,
    /// Cosine similarity of the query and the best window, in [-1, 1].
    pub score: f32,
    /// Matches of the query's and the best window's patches that one homography explains, when
    /// the answer was re-ranked by local matches (`--rerank K`); null otherwise.
    pub inliers: Option<usize>,
    /// What the order follows: `score`, plus the weighted share of verified patches when
    /// re-ranked.
    pub rank_score: f32,
    /// Calibrated probability that this panorama is a true match (see `search::confidence`); null
    /// when no calibration fits the gallery's encoder and window plan.
    pub confidence: Option<f64>,
    /// The photo's estimated centre yaw in the panorama: the best window's, refined between its
    /// neighbours' scores.
    pub yaw_deg: f64,
    pub window: WindowAnswer,
}

#[derive(Debug, Clone, Serialize)]
pub struct WindowAnswer {
    pub index: u32,
    /// Centre yaw from the panorama's left edge, degrees.
    pub yaw_deg: f64,
    pub fov_deg: f64,
    /// Tilt of the window's view above the horizon, degrees (its bank's).
    pub pitch_deg: f64,
    /// Compass bearing the photo looks along (from the refined yaw); null when the panorama's
    /// heading is unknown.
    pub heading_deg: Option<f64>,
    /// In stored-panorama pixels; `x + width` may pass the right edge and wrap to column 0.
    pub bbox: PixelBox,
}

#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Timing {
    pub decode: f64,
    pub encode: f64,
    pub search: f64,
    /// Re-ranking by local matches (0 when off).
    pub rerank: f64,
    pub total: f64,
}

/// Encodes `photo` (decoded upright), searches `snapshot` and, with a `reranker`, re-ranks the top
/// K by local matches. `exif` is what the photo's EXIF says (`PhotoExif::read` of its bytes);
/// `decode_ms` is what decoding the photo took.
#[allow(clippy::too_many_arguments)]
pub fn localize(
    encoder: &Encoder,
    snapshot: &dyn StoreView,
    photo: &RgbImage,
    exif: &PhotoExif,
    params: &SearchParams,
    reranker: Option<&Reranker>,
    calibration: Option<&Calibration>,
    decode_ms: f64,
) -> anyhow::Result<LocalizeResponse> {
    let ranked = rank(encoder, snapshot, photo, params, reranker, &HashSet::new())?;
    let timing = Timing { decode: decode_ms, total: decode_ms + ranked.timing.total, ..ranked.timing };
    Ok(LocalizeResponse {
        results: ranked
            .hits
            .iter()
            .enumerate()
            .zip(&ranked.margins)
            .map(|((i, hit), &margin)| {
                let confidence = calibration.map(|c| c.probability(f64::from(hit.rank_score), f64::from(margin)));
                answer(i + 1, hit, confidence)
            })
            .collect(),
        photo: exif.describe(photo.width(), photo.height()),
        timing_ms: timing,
        encoder: encoder.id().0.clone(),
    })
}

/// The top `params.top_n` panoramas in the answer's order, each with the margin its confidence
/// reads; what `localize` answers and what `calibrate` fits the confidence on, so the two read
/// the same features.
pub struct Ranking {
    pub hits: Vec<Reranked>,
    /// Per hit: its rank score's margin over the best candidate at another place.
    pub margins: Vec<f32>,
    /// Encode, search and re-rank times (decode is the caller's).
    pub timing: Timing,
}

/// Encodes, searches and (with a `reranker`) re-ranks, leaving out the `excluded` panoramas as
/// if the gallery lacked them (`eval`'s neighbour queries exclude their source).
pub fn rank(
    encoder: &Encoder,
    snapshot: &dyn StoreView,
    photo: &RgbImage,
    params: &SearchParams,
    reranker: Option<&Reranker>,
    excluded: &HashSet<i64>,
) -> anyhow::Result<Ranking> {
    let start = Instant::now();
    let (query, local) = rerank::encode_query(encoder, photo, reranker)?;
    let encode = start.elapsed().as_secs_f64() * 1e3;
    let start = Instant::now();
    let wanted = reranker.map_or(params.top_n, |r| r.candidates(params.top_n));
    let wide = SearchParams { top_n: wanted + excluded.len(), ..*params };
    let (mut hits, _) = search::search(snapshot, &query, &wide)?;
    hits.retain(|h| !excluded.contains(&h.panorama.id));
    let search = start.elapsed().as_secs_f64() * 1e3;
    let start = Instant::now();
    let reranked = matches!((reranker, &local), (Some(_), Some(_)));
    let mut hits = match (reranker, &local) {
        (Some(reranker), Some(local)) => reranker.rerank(snapshot, hits, local),
        _ => rerank::unranked(hits),
    };
    let mut margins = rank_margins(&hits, reranked);
    hits.truncate(params.top_n);
    margins.truncate(params.top_n);
    let rerank = start.elapsed().as_secs_f64() * 1e3;
    let timing = Timing { decode: 0.0, encode, search, rerank, total: encode + search + rerank };
    Ok(Ranking { hits, margins, timing })
}

/// The confidence model for answers of `gallery` ranked by `reranker` (None: the search's order):
/// the gallery's own fit for that ranking, else the built-in one.
pub async fn calibration(gallery: &impl Store, reranker: Option<&Reranker>) -> anyhow::Result<Option<Calibration>> {
    confidence::for_gallery(gallery, reranker.map(Reranker::ranking).as_deref()).await
}

/// Each hit's margin over the best candidate at another place, in the order's own scores: the
/// search's margin ([`search::Hit::margin`], over every candidate it scored) when the order is the
/// search's, else over the re-ranked candidates by rank score.
fn rank_margins(hits: &[Reranked], reranked: bool) -> Vec<f32> {
    if !reranked {
        return hits.iter().map(|r| r.hit.margin).collect();
    }
    let mut ranked: Vec<(f32, &PanoramaRecord)> =
        hits.iter().map(|r| (r.rank_score, r.hit.panorama.as_ref())).collect();
    ranked.sort_by(|a, b| b.0.total_cmp(&a.0));
    hits.iter().map(|r| search::margin_over_other_places(r.rank_score, &r.hit.panorama, &ranked)).collect()
}

fn answer(rank: usize, reranked: &Reranked, confidence: Option<f64>) -> LocalizeResult {
    let hit = &reranked.hit;
    let p = &hit.panorama;
    LocalizeResult {
        rank,
        panorama_id: p.id,
        external_id: p.external_id.clone(),
        lat: p.position.map(|x| x.0),
        lon: p.position.map(|x| x.1),
        score: hit.score,
        inliers: reranked.verification.map(|v| v.inliers),
        rank_score: reranked.rank_score,
        confidence,
        yaw_deg: hit.yaw_deg,
        window: WindowAnswer {
            index: hit.window.index,
            yaw_deg: hit.window.yaw_deg,
            fov_deg: hit.window.fov_deg,
            pitch_deg: hit.window.pitch_deg,
            heading_deg: search::compass_heading(
                p.heading_deg,
                p.coverage.map_or(360.0, |c| c.horizontal_deg),
                hit.yaw_deg,
            ),
            bbox: hit.window.bbox,
        },
    }
}
