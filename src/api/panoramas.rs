//! Public read routes: panorama metadata, the stored image (whole, downscaled, or one window's
//! rendered view), and listing by bounding box.

use std::collections::HashMap;
use std::io::Cursor;

use axum::Json;
use axum::body::Body;
use axum::extract::{Path, Query, State};
use axum::http::header;
use axum::response::{IntoResponse, Response};
use image::RgbImage;
use serde::Serialize;

use super::SharedState;
use super::error::{ApiError, ApiResult};
use super::localize::{image_error, pool_error};
use crate::encoder::preprocess;
use crate::gallery::{BBox, PanoramaRecord, Store, StoreView};
use crate::imageops::{self, ResizeFilter};

#[derive(Debug, Serialize)]
pub struct PanoramaView {
    pub id: i64,
    pub external_id: Option<String>,
    pub lat: Option<f64>,
    pub lon: Option<f64>,
    pub heading_deg: Option<f64>,
    pub captured_at: Option<String>,
    pub width: u32,
    pub height: u32,
    pub window_count: u32,
    pub image_url: String,
    pub created_at: String,
}

impl From<&PanoramaRecord> for PanoramaView {
    fn from(p: &PanoramaRecord) -> Self {
        Self {
            id: p.id,
            external_id: p.external_id.clone(),
            lat: p.position.map(|x| x.0),
            lon: p.position.map(|x| x.1),
            heading_deg: p.heading_deg,
            captured_at: p.captured_at.clone(),
            width: p.width,
            height: p.height,
            window_count: p.windows.count(),
            image_url: format!("/v1/panoramas/{}/image", p.id),
            created_at: p.created_at.clone(),
        }
    }
}

#[derive(Serialize)]
pub struct PanoramaList {
    pub panoramas: Vec<PanoramaView>,
    /// More panoramas matched than `limit` returned.
    pub truncated: bool,
}

pub const DEFAULT_LIST_LIMIT: usize = 100;
pub const MAX_LIST_LIMIT: usize = 1000;

pub async fn list(
    State(state): State<SharedState>,
    Query(query): Query<HashMap<String, String>>,
) -> ApiResult<Json<PanoramaList>> {
    let service = state.service()?;
    let limit =
        match query.get("limit") {
            None => DEFAULT_LIST_LIMIT,
            Some(text) => text.parse().ok().filter(|n| (1..=MAX_LIST_LIMIT).contains(n)).ok_or_else(|| {
                ApiError::bad_request("invalid_field", format!("limit must be in 1..={MAX_LIST_LIMIT}"))
            })?,
        };
    let bbox = query.get("bbox").map(|text| parse_bbox(text)).transpose()?;
    let bbox = bbox.map(|[min_lon, min_lat, max_lon, max_lat]| BBox { min_lat, min_lon, max_lat, max_lon });
    let snapshot = service.store.snapshot();
    // One more than the limit tells whether the list was cut.
    let matched = snapshot.panoramas_in(bbox, limit + 1);
    let panoramas: Vec<PanoramaView> = matched.iter().take(limit).map(|p| PanoramaView::from(&***p)).collect();
    Ok(Json(PanoramaList { panoramas, truncated: matched.len() > limit }))
}

/// `minlon,minlat,maxlon,maxlat` in degrees.
fn parse_bbox(text: &str) -> ApiResult<[f64; 4]> {
    let bad = || ApiError::bad_request("invalid_field", "bbox must be minlon,minlat,maxlon,maxlat in degrees");
    let values: Vec<f64> =
        text.split(',').map(|v| v.trim().parse::<f64>()).collect::<Result<_, _>>().map_err(|_| bad())?;
    let [min_lon, min_lat, max_lon, max_lat] = <[f64; 4]>::try_from(values).map_err(|_| bad())?;
    let ok = [min_lon, max_lon].iter().all(|v| (-180.0..=180.0).contains(v))
        && [min_lat, max_lat].iter().all(|v| (-90.0..=90.0).contains(v))
        && min_lon <= max_lon
        && min_lat <= max_lat;
    if !ok {
        return Err(bad());
    }
    Ok([min_lon, min_lat, max_lon, max_lat])
}

fn parse_id(text: &str) -> ApiResult<i64> {
    text.parse().map_err(|_| ApiError::bad_request("invalid_id", format!("{text:?} is not a panorama id")))
}

fn record(
    state: &SharedState,
    id: &str,
) -> ApiResult<(std::sync::Arc<super::Service>, std::sync::Arc<PanoramaRecord>)> {
    let service = state.service()?;
    let id = parse_id(id)?;
    let record = service
        .store
        .snapshot()
        .panorama(id)
        .cloned()
        .ok_or_else(|| ApiError::not_found(format!("no searchable panorama {id}")))?;
    Ok((service, record))
}

pub async fn get_one(State(state): State<SharedState>, Path(id): Path<String>) -> ApiResult<Json<PanoramaView>> {
    let (_, record) = record(&state, &id)?;
    Ok(Json(PanoramaView::from(&*record)))
}

/// The stored image as ingested; `?max_width=W` a downscaled JPEG; `?window=K` window K's view as
/// the encoder saw it.
pub async fn image(
    State(state): State<SharedState>,
    Path(id): Path<String>,
    Query(query): Query<HashMap<String, String>>,
) -> ApiResult<Response> {
    let (service, record) = record(&state, &id)?;
    let window: Option<u32> = query
        .get("window")
        .map(|k| k.parse().map_err(|_| ApiError::bad_request("invalid_field", "window must be a window index")))
        .transpose()?;
    let max_width: Option<u32> = query
        .get("max_width")
        .map(|w| {
            w.parse()
                .ok()
                .filter(|w| (16..=8192).contains(w))
                .ok_or_else(|| ApiError::bad_request("invalid_field", "max_width must be in 16..=8192"))
        })
        .transpose()?;
    let windows = service.store.config().windows;
    let coverage = record.coverage;
    // Planning is cheap and decoding is not: an unknown window is refused before the image is read
    // (`render_window` plans again from the decoded size, which the record's size matches).
    if let Some(k) = window {
        let planned = windows.plan_covering(record.width, record.height, coverage).map_err(ApiError::from)?;
        if !planned.iter().any(|w| w.index == k) {
            return Err(ApiError::not_found(format!("panorama {} has no window {k}", record.id)));
        }
    }
    // Through the store: a file of a gallery directory, or the database's row that every node reads.
    let bytes = service.store.read_image(&record.image_path, &record.image_sha256).await?;
    if window.is_none() && max_width.is_none_or(|w| w >= record.width) {
        let content_type = match crate::image_kind::ImageKind::sniff(&bytes) {
            Some(crate::image_kind::ImageKind::Png) => "image/png",
            Some(crate::image_kind::ImageKind::Webp) => "image/webp",
            _ => "image/jpeg",
        };
        return Ok(cached((content_type, bytes)));
    }
    let limit = state.config.max_panorama_pixels;
    let jpeg = state
        .pool
        .run(move || -> ApiResult<Vec<u8>> {
            let panorama = preprocess::decode_image(&bytes, limit).map_err(image_error)?;
            let view = match window {
                Some(k) => {
                    windows
                        .render_window(&panorama, coverage, k)
                        .map_err(ApiError::from)?
                        .ok_or_else(|| ApiError::not_found(format!("no window {k}")))?
                        .1
                }
                None => panorama,
            };
            let view = match max_width {
                Some(w) if w < view.width() => {
                    let h = ((view.height() as f64 * w as f64 / view.width() as f64).round() as u32).max(1);
                    imageops::resize(&view, w, h, ResizeFilter::Bilinear, None).map_err(ApiError::from)?
                }
                _ => view,
            };
            encode_jpeg(&view).map_err(ApiError::from)
        })
        .await
        .map_err(pool_error)??;
    Ok(cached(("image/jpeg", jpeg)))
}

fn encode_jpeg(image: &RgbImage) -> anyhow::Result<Vec<u8>> {
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(Cursor::new(&mut out), 85).encode_image(image)?;
    Ok(out)
}

/// Stored images never change under an id (a re-ingest gets a new id), so caches may keep them.
fn cached((content_type, bytes): (&'static str, Vec<u8>)) -> Response {
    ([(header::CONTENT_TYPE, content_type), (header::CACHE_CONTROL, "public, max-age=86400")], Body::from(bytes))
        .into_response()
}
