//! Public read routes: panorama metadata, the stored image (whole, downscaled, or one window's
//! rendered view), and listing by bounding box.

use std::collections::HashMap;
use std::io::Cursor;

use axum::Json;
use axum::body::{Body, Bytes};
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use futures_util::StreamExt;
use image::RgbImage;
use serde::Serialize;
use tokio::io::AsyncReadExt;

use super::SharedState;
use super::error::{ApiError, ApiResult};
use super::localize::image_error;
use super::pool::PoolError;
use super::renditions::{self, Rendition};
use crate::encoder::preprocess;
use crate::gallery::{BBox, ImageSource, PanoramaRecord, Store, StoreView};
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

/// The stored image as ingested; `?max_width=W` a downscaled JPEG (at most W wide, one of
/// `renditions::WIDTHS`); `?window=K` window K's view as the encoder saw it. The stored file is
/// streamed as it is read; renders run on the render pool, never the photos',
/// one per ETag at a time, and are cached.
pub async fn image(
    State(state): State<SharedState>,
    Path(id): Path<String>,
    Query(query): Query<HashMap<String, String>>,
    headers: HeaderMap,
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
    let rendition = Rendition::asked(window, max_width, record.width);
    let etag = rendition.etag(&record.image_sha256);
    let revalidated = headers
        .get(header::IF_NONE_MATCH)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| renditions::if_none_match_names(v, &etag));
    if revalidated {
        return Ok(with_validators(StatusCode::NOT_MODIFIED.into_response(), &etag));
    }
    if rendition.is_stored_file() {
        return stored_file_response(open_image(&service, &record).await?, &etag).await;
    }
    let render = || async {
        let admission = state.renders.admit().map_err(render_error)?;
        let limit = state.config.max_panorama_pixels;
        let runtime = tokio::runtime::Handle::current();
        let (service, record) = (service.clone(), record.clone());
        let jpeg = state
            .renders
            .run_admitted(admission, move || -> ApiResult<Vec<u8>> {
                // Read once the render runs, not while it waits: a queued render holds no image (over
                // PostgreSQL the image is its bytes), so only the running renders' images are in memory.
                let source = runtime.block_on(open_image(&service, &record))?;
                let bytes = source.into_bytes_blocking().map_err(|e| ApiError::from(anyhow::Error::from(e)))?;
                let panorama = preprocess::decode_image(&bytes, limit).map_err(image_error)?;
                drop(bytes);
                let view = match rendition.window {
                    Some(k) => {
                        windows
                            .render_window(&panorama, coverage, k)
                            .map_err(ApiError::from)?
                            .ok_or_else(|| ApiError::not_found(format!("no window {k}")))?
                            .1
                    }
                    None => panorama,
                };
                let view = match rendition.width {
                    Some(w) if w < view.width() => {
                        let h = ((view.height() as f64 * w as f64 / view.width() as f64).round() as u32).max(1);
                        imageops::resize(&view, w, h, ResizeFilter::Bilinear, None).map_err(ApiError::from)?
                    }
                    _ => view,
                };
                encode_jpeg(&view).map_err(ApiError::from)
            })
            .await
            .map_err(render_error)??;
        Ok::<_, ApiError>(Bytes::from(jpeg))
    };
    let jpeg = state.rendered.get_or_render(&etag, render).await?;
    Ok(image_response("image/jpeg", Body::from(jpeg), &etag))
}

/// A panorama's stored image, through the store: a file of a gallery directory, or the database's
/// row that every node reads.
async fn open_image(service: &super::Service, record: &PanoramaRecord) -> ApiResult<ImageSource> {
    service
        .store
        .open_image(&record.image_path, &record.image_sha256)
        .await
        .map_err(store_error)?
        .ok_or_else(|| ApiError::not_found(format!("panorama {}'s image is no longer stored", record.id)))
}

/// The read size of a streamed image: what a slow reader's response holds at a time.
const STREAM_CHUNK: usize = 64 << 10;

/// The stored file, sent as it is read (its first chunk read here, to name its type).
async fn stored_file_response(source: ImageSource, etag: &str) -> ApiResult<Response> {
    let len = source.len();
    let (first, rest) = match source {
        ImageSource::Bytes(bytes) => (Bytes::from(bytes), None),
        ImageSource::File { mut file, len } => {
            let mut first = vec![0; STREAM_CHUNK.min(usize::try_from(len).unwrap_or(usize::MAX))];
            file.read_exact(&mut first).await.map_err(|e| ApiError::from(anyhow::Error::from(e)))?;
            let left = len - first.len() as u64;
            (Bytes::from(first), Some((file, left)))
        }
    };
    let content_type = match crate::image_kind::ImageKind::sniff(&first) {
        Some(crate::image_kind::ImageKind::Png) => "image/png",
        Some(crate::image_kind::ImageKind::Webp) => "image/webp",
        _ => "image/jpeg",
    };
    let body = match rest {
        None => Body::from(first),
        Some((file, left)) => {
            let head = futures_util::stream::once(std::future::ready(Ok::<_, std::io::Error>(first)));
            Body::from_stream(head.chain(file_chunks(file, left)))
        }
    };
    let mut response = image_response(content_type, body, etag);
    response.headers_mut().insert(header::CONTENT_LENGTH, HeaderValue::from(len));
    Ok(response)
}

/// The next `left` bytes of `file`, a chunk at a time, each read when the last has been sent.
fn file_chunks(
    file: tokio::fs::File,
    left: u64,
) -> impl futures_util::Stream<Item = std::io::Result<Bytes>> + Send + 'static {
    futures_util::stream::unfold((file, left), |(mut file, left)| async move {
        if left == 0 {
            return None;
        }
        let mut chunk = vec![0; STREAM_CHUNK.min(usize::try_from(left).unwrap_or(usize::MAX))];
        match file.read(&mut chunk).await {
            Ok(0) => Some((Err(std::io::Error::from(std::io::ErrorKind::UnexpectedEof)), (file, 0))),
            Ok(n) => {
                chunk.truncate(n);
                Some((Ok(Bytes::from(chunk)), (file, left - n as u64)))
            }
            Err(e) => Some((Err(e), (file, 0))),
        }
    })
}

/// An image answer with its validators.
fn image_response(content_type: &'static str, body: Body, etag: &str) -> Response {
    let mut response = ([(header::CONTENT_TYPE, content_type)], body).into_response();
    response = with_validators(response, etag);
    response
}

/// How long a browser may reuse an image without asking. Private: a shared cache would keep
/// serving a deleted panorama; short: a client asks again soon, and the ETag makes that a 304.
const CACHE_CONTROL: &str = "private, max-age=300";

fn with_validators(mut response: Response, etag: &str) -> Response {
    let headers = response.headers_mut();
    headers.insert(header::CACHE_CONTROL, HeaderValue::from_static(CACHE_CONTROL));
    if let Ok(etag) = HeaderValue::from_str(etag) {
        headers.insert(header::ETAG, etag);
    }
    response
}

/// A store's error reading an image: 503 when the database's places for image reads are taken.
fn store_error(err: anyhow::Error) -> ApiError {
    if err.downcast_ref::<crate::pgstore::ImageReadsBusy>().is_some() {
        return ApiError::busy("the server is busy reading other images; retry shortly", 1);
    }
    ApiError::from(err)
}

/// The render pool full: this route alone is refused.
fn render_error(err: PoolError) -> ApiError {
    match err {
        PoolError::Panicked => ApiError::internal(&anyhow::anyhow!("an image render panicked")),
        _ => ApiError::busy("the server is busy rendering other images; retry shortly", 1),
    }
}

fn encode_jpeg(image: &RgbImage) -> anyhow::Result<Vec<u8>> {
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(Cursor::new(&mut out), 85).encode_image(image)?;
    Ok(out)
}
