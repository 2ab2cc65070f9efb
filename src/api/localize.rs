//! `POST /v1/localize`: a photo in, the ranked panoramas out (the answer type is
//! `crate::localize::LocalizeResponse`, shared with `panoloc localize --json`).

use std::collections::HashMap;
use std::time::Instant;

use axum::Json;
use axum::extract::{ConnectInfo, Query, Request, State};
use axum::http::StatusCode;

use super::SharedState;
use super::error::{ApiError, ApiResult};
use super::pool::PoolError;
use super::upload::{UploadedImage, read_upload};
use crate::encoder::preprocess::{self, TooManyPixels};
use crate::gallery::Store;
use crate::localize::{self, LocalizeResponse};
use crate::photo_exif::PhotoExif;
use crate::search::{GpsPrior, SearchParams};

/// Decoded bytes past which a photo is heavy: 48 MiB, 16 Mpx of RGB8 (a 12 Mpx phone photo is
/// 36 MB; a 16-bit RGBA photo counts 8 bytes a pixel). Its decode alone takes many photos' time.
pub const HEAVY_PHOTO_BYTES: u64 = 48 << 20;
/// The heavy lane: one thread at nice 15 (below the runtime's requests), one photo running and one
/// waiting; past that, 503 for heavy photos alone (at most two decoded heavy photos in memory).
pub const HEAVY_WORKERS: usize = 1;
pub const HEAVY_QUEUE: usize = 1;
pub const HEAVY_NICENESS: i32 = 15;

/// The smallest photo side that can be localized (the encoder sees 224 x 224).
pub const MIN_PHOTO_SIDE: u32 = 32;

/// 400 `image_too_small` below `min_w` x `min_h`.
pub fn check_min_size(width: u32, height: u32, min_w: u32, min_h: u32, what: &str) -> ApiResult<()> {
    if width < min_w || height < min_h {
        return Err(ApiError::bad_request(
            "image_too_small",
            format!("the {what} is {width}x{height}; it must be at least {min_w}x{min_h} pixels"),
        ));
    }
    Ok(())
}

pub async fn localize(
    State(state): State<SharedState>,
    Query(query): Query<HashMap<String, String>>,
    request: Request,
) -> ApiResult<Json<LocalizeResponse>> {
    let service = state.service()?;
    if let (Some(limiter), Some(ConnectInfo(peer))) =
        (&state.rate_limit, request.extensions().get::<ConnectInfo<std::net::SocketAddr>>())
    {
        limiter.check(super::rate_limit::client_ip(peer.ip(), request.headers(), &state.config.trusted_proxies))?;
    }
    // A pool that would refuse the photo now refuses it before a byte of the body is read. Its
    // place is taken only once the body is here, so a client that trickles its body holds its
    // connection and its bytes (both bounded: `body_limits`), never a place another photo needs.
    state.pool.would_admit_by_wait().map_err(pool_error)?;
    let upload = read_upload(request, state.config.max_query_bytes, query).await?;
    let params = search_params(&upload, &state)?;
    let heavy = preprocess::decoded_bytes(&upload.bytes).is_some_and(|bytes| bytes > state.config.heavy_photo_bytes);
    let max_pixels = state.config.max_query_pixels;
    let snapshot = service.store.snapshot();
    let job = move || {
        let start = Instant::now();
        let photo = preprocess::decode_image(&upload.bytes, max_pixels).map_err(image_error)?;
        check_min_size(photo.width(), photo.height(), MIN_PHOTO_SIDE, MIN_PHOTO_SIDE, "photo")?;
        let decode_ms = start.elapsed().as_secs_f64() * 1e3;
        let reranker = service.reranker.as_ref();
        let calibration = service.calibration.as_ref();
        let exif = PhotoExif::read(&upload.bytes);
        let answer =
            localize::localize(&service.encoder, &snapshot, &photo, &exif, &params, reranker, calibration, decode_ms)
                .map_err(ApiError::from)?;
        Ok::<_, ApiError>((answer, start.elapsed()))
    };
    if heavy {
        // Its own places and a low priority: what it costs is not what the encode pool measures.
        let heavy_bytes = state.config.heavy_photo_bytes;
        let (answer, _) = state.heavy.run(job).await.map_err(|e| heavy_pool_error(e, heavy_bytes))??;
        return Ok(Json(answer));
    }
    let admission = state.pool.admit_by_wait().map_err(pool_error)?;
    let (answer, took) = state.pool.run_admitted(admission, job).await.map_err(pool_error)??;
    // Only photos that were searched: a quick refusal of a bad image says nothing of the queue's pace.
    state.pool.record_service(took);
    Ok(Json(answer))
}

fn search_params(upload: &UploadedImage, state: &SharedState) -> ApiResult<SearchParams> {
    let top_n: usize = upload.field("top_n")?.unwrap_or(5);
    let top_n =
        SearchParams::checked_top_n(top_n).map_err(|e| ApiError::bad_request("invalid_field", e.to_string()))?;
    let prior = match (upload.field::<f64>("lat")?, upload.field::<f64>("lon")?, upload.field::<f64>("radius_m")?) {
        (None, None, None) => None,
        (Some(lat), Some(lon), Some(radius_m)) => {
            let prior = GpsPrior { lat, lon, radius_m };
            prior.validate().map_err(|e| ApiError::bad_request("invalid_field", e.to_string()))?;
            Some(prior)
        }
        _ => return Err(ApiError::bad_request("invalid_field", "a GPS prior needs all of lat, lon and radius_m")),
    };
    Ok(SearchParams { top_n, ef: state.config.ef, ann_k: state.config.ann_k, exact: false, prior })
}

/// A decode failure is the client's: 413 for too many pixels, 400 otherwise.
pub fn image_error(err: anyhow::Error) -> ApiError {
    if let Some(big) = err.downcast_ref::<TooManyPixels>() {
        return ApiError::new(StatusCode::PAYLOAD_TOO_LARGE, "image_too_large", big.to_string());
    }
    ApiError::bad_request("invalid_image", format!("{err:#}"))
}

/// The heavy lane is full: the message says how to avoid it.
fn heavy_pool_error(err: PoolError, heavy_bytes: u64) -> ApiError {
    match err {
        PoolError::Busy | PoolError::WaitTooLong { .. } => ApiError::busy(
            format!(
                "the server is busy decoding other large photos; retry shortly, or send one that decodes to \
                 at most {:.1} Mpx of 8-bit RGB",
                heavy_bytes as f64 / 3e6
            ),
            1,
        ),
        other => pool_error(other),
    }
}

pub fn pool_error(err: PoolError) -> ApiError {
    match &err {
        PoolError::Busy => ApiError::busy("the server is busy encoding other photos; retry shortly", 1),
        PoolError::WaitTooLong { .. } => {
            let retry_after = err.retry_after_s();
            ApiError::busy(format!("the server is busy: {err}; retry shortly"), retry_after)
        }
        PoolError::Panicked => ApiError::internal(&anyhow::anyhow!("an encode job panicked")),
    }
}
