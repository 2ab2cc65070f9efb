//! Admin routes for map providers: ingest a panorama, follow its job, delete a panorama.
//!
//! They need `Authorization: Bearer <PANOLOC_ADMIN_TOKEN>`, compared in constant time; with no
//! token configured (or a read-only server) they answer 403. An upload is acknowledged (202) only
//! after its image and job are durable; indexing follows in the background.

use std::collections::HashMap;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use axum::Json;
use axum::extract::{Path, Query, Request, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Serialize;

use super::SharedState;
use super::error::{ApiError, ApiResult, clip};
use super::localize::{check_min_size, image_error, pool_error};
use super::upload::read_upload;
use crate::encoder::preprocess;
use crate::gallery::{EnqueueError, IngestJob, JobState, PanoramaMeta, Store, Upload};
use crate::windows::Coverage;

/// The narrowest panorama accepted (and half that high): at 16 windows of 60°, a narrower one gives
/// windows of under 85 source pixels for the encoder's 224.
pub const MIN_PANORAMA_WIDTH: u32 = 512;

/// Checks the bearer token without leaking, through timing, how much of it matched.
fn authorize(state: &SharedState, headers: &HeaderMap) -> ApiResult<()> {
    let Some(expected) = state.config.admin_token.as_deref().filter(|_| !state.config.read_only) else {
        return Err(ApiError::new(
            StatusCode::FORBIDDEN,
            "admin_disabled",
            "admin routes are disabled: start the server with PANOLOC_ADMIN_TOKEN (and not --read-only)",
        ));
    };
    let given = headers.get(header::AUTHORIZATION).and_then(|v| v.to_str().ok()).and_then(bearer_token).unwrap_or("");
    let authorized = constant_time_eq(given.as_bytes(), expected.as_bytes());
    // At trace, what a debugging operator wants to see here, without the token itself (tests/security.rs).
    tracing::trace!(presented_bytes = given.len(), authorized, "admin bearer token checked");
    if !authorized {
        return Err(ApiError::new(StatusCode::UNAUTHORIZED, "unauthorized", "a valid admin bearer token is required"));
    }
    Ok(())
}

/// The token of an `Authorization: Bearer <token>` value; the scheme's case does not matter (RFC 6750,
/// after RFC 9110's auth-scheme), and one or more spaces may follow it.
fn bearer_token(value: &str) -> Option<&str> {
    let (scheme, token) = value.split_once(' ')?;
    scheme.eq_ignore_ascii_case("bearer").then(|| token.trim_start_matches(' '))
}

/// Equal-length inputs take the same time whatever their contents; the length itself is not secret.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    let diff = a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y));
    std::hint::black_box(diff) == 0
}

#[derive(Debug, Serialize)]
pub struct JobView {
    pub job_id: i64,
    pub panorama_id: i64,
    pub state: JobState,
    pub error: Option<String>,
    pub image_sha256: String,
    pub job_url: String,
    pub panorama_url: String,
    pub created_at: String,
    pub updated_at: String,
}

impl From<&IngestJob> for JobView {
    fn from(job: &IngestJob) -> Self {
        Self {
            job_id: job.id,
            panorama_id: job.panorama_id,
            state: job.state,
            error: job.error.clone(),
            image_sha256: job.image_sha256.clone(),
            job_url: format!("/v1/admin/jobs/{}", job.id),
            panorama_url: format!("/v1/panoramas/{}", job.panorama_id),
            created_at: job.created_at.clone(),
            updated_at: job.updated_at.clone(),
        }
    }
}

/// 202 while queued, 200 once done, 422 when indexing failed.
fn job_response(job: &IngestJob) -> Response {
    let status = match job.state {
        JobState::Queued => StatusCode::ACCEPTED,
        JobState::Done | JobState::Cancelled => StatusCode::OK,
        JobState::Failed => StatusCode::UNPROCESSABLE_ENTITY,
    };
    let url = format!("/v1/admin/jobs/{}", job.id);
    (status, [(header::LOCATION, url)], Json(JobView::from(job))).into_response()
}

/// An upload without declared coverage must be a full 360° x 180° panorama; the answer names the
/// upload's own coverage fields (not a manifest the client never sent).
fn check_full_panorama(width: u32, height: u32) -> ApiResult<()> {
    crate::windows::check_equirectangular(width, height).map_err(|_| {
        ApiError::bad_request(
            "invalid_panorama",
            format!(
                "the uploaded image is {width}x{height}; a full 360° x 180° equirectangular panorama is 2:1 \
                 (width = 2 x height). For a partial panorama, send the fields h_coverage_deg (degrees of yaw \
                 from its left edge, up to 360) and v_coverage_deg (degrees of latitude centred on the horizon, \
                 up to 180)"
            ),
        )
    })
}

/// The upload's declared coverage: both fields or neither, within (0, 360] x (0, 180] degrees.
fn declared_coverage(h: Option<f64>, v: Option<f64>) -> ApiResult<Option<Coverage>> {
    match (h, v) {
        (None, None) => Ok(None),
        (Some(h), Some(v)) => Coverage::new(h, v).map(Some).map_err(|_| {
            ApiError::bad_request(
                "invalid_field",
                format!("h_coverage_deg must be in (0, 360] and v_coverage_deg in (0, 180], got {h} and {v}"),
            )
        }),
        _ => Err(ApiError::bad_request("invalid_field", "h_coverage_deg and v_coverage_deg must be given together")),
    }
}

pub async fn ingest(
    State(state): State<SharedState>,
    Query(query): Query<HashMap<String, String>>,
    request: Request,
) -> ApiResult<Response> {
    authorize(&state, request.headers())?;
    let service = state.service()?;
    let wait = matches!(query.get("wait").map(String::as_str), Some("true" | "1"));
    // A full pool refuses before a byte of the body is read; the place (the pool checks the
    // upload) is taken once the body is here, so a slow upload never holds one.
    if state.pool.depth() >= state.pool.capacity() {
        return Err(pool_error(super::pool::PoolError::Busy));
    }
    let upload = read_upload(request, state.config.max_upload_bytes, query).await?;
    let lat: f64 = upload.field("lat")?.ok_or_else(|| ApiError::bad_request("missing_field", "lat is required"))?;
    let lon: f64 = upload.field("lon")?.ok_or_else(|| ApiError::bad_request("missing_field", "lon is required"))?;
    if !(-90.0..=90.0).contains(&lat) || !(-180.0..=180.0).contains(&lon) {
        return Err(ApiError::bad_request("invalid_field", "lat must be in [-90, 90] and lon in [-180, 180]"));
    }
    let heading_deg: Option<f64> = upload.field("heading_deg")?;
    if heading_deg.is_some_and(|h| !h.is_finite()) {
        return Err(ApiError::bad_request("invalid_field", "heading_deg must be a number of degrees"));
    }
    let coverage = declared_coverage(upload.field("h_coverage_deg")?, upload.field("v_coverage_deg")?)?;
    let meta = PanoramaMeta {
        external_id: upload.field::<String>("external_id")?,
        position: Some((lat, lon)),
        heading_deg: heading_deg.map(|h| h.rem_euclid(360.0)),
        captured_at: upload
            .field::<String>("captured_at")?
            .map(|text| crate::capture_time::normalize(&text))
            .transpose()
            .map_err(|e| ApiError::bad_request("invalid_field", format!("{e:#}")))?,
        coverage,
    };

    // Decode it all now, so a truncated or oversized upload is a 4xx here rather than a failed job.
    let admission = state.pool.admit().map_err(pool_error)?;
    let windows = service.store.config().windows;
    let limit = state.config.max_panorama_pixels;
    let bytes = upload.bytes.clone();
    // On the pool, as the decoding is: hashing 128 MiB takes a tenth of a second.
    let sha256 = state
        .pool
        .run_admitted(admission, move || -> ApiResult<String> {
            let panorama = preprocess::decode_image(&bytes, limit).map_err(image_error)?;
            check_min_size(
                panorama.width(),
                panorama.height(),
                MIN_PANORAMA_WIDTH,
                MIN_PANORAMA_WIDTH / 2,
                "panorama",
            )?;
            if coverage.is_none() {
                check_full_panorama(panorama.width(), panorama.height())?;
            }
            // A partial panorama too narrow for one window is refused here, not failed as a job.
            let plan = windows
                .plan_covering(panorama.width(), panorama.height(), coverage)
                .map_err(|e| ApiError::bad_request("invalid_panorama", format!("{e:#}")))?;
            if plan.is_empty() {
                return Err(ApiError::bad_request(
                    "invalid_panorama",
                    "the declared coverage is narrower than one window of the gallery's plan",
                ));
            }
            crate::sha256::hex(&bytes[..]).map_err(|e| ApiError::internal(&e.into()))
        })
        .await
        .map_err(pool_error)??;

    let enqueued = service
        .store
        .enqueue(Upload { meta, image_bytes: &upload.bytes, image_extension: upload.extension, image_sha256: sha256 })
        .await;
    match &enqueued {
        Ok((_, true)) => service.disk_full.store(false, Ordering::Relaxed),
        Err(EnqueueError::Other(e)) if crate::gallery::is_disk_full(e) => {
            service.disk_full.store(true, Ordering::Relaxed)
        }
        _ => {}
    }
    let (job, _new) = enqueued.map_err(|e| match e {
        EnqueueError::ExternalIdTaken(external_id, id) => ApiError::new(
            StatusCode::CONFLICT,
            "conflict",
            format!("external id {:?} already belongs to panorama {id}", clip(&external_id)),
        ),
        EnqueueError::QueuedWithOtherFields(_) => ApiError::new(StatusCode::CONFLICT, "conflict", e.to_string()),
        EnqueueError::Other(e) => ApiError::from(e),
    })?;
    service.ingest_wakeup.notify_one();
    if !wait || job.state != JobState::Queued {
        return Ok(job_response(&job));
    }
    // Wait for the worker, within the request's time budget; still queued after it is a 202.
    let mut finished = service.job_finished.subscribe();
    let deadline = Instant::now() + state.config.request_timeout.mul_f64(0.8);
    loop {
        let current = service.store.job(job.id).await?.unwrap_or(job.clone());
        if current.state != JobState::Queued {
            return Ok(job_response(&current));
        }
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Ok(job_response(&current));
        }
        // A lagged receiver just re-checks; the catalog is the truth.
        let _ = tokio::time::timeout(left.min(Duration::from_secs(1)), finished.recv()).await;
    }
}

pub async fn job(State(state): State<SharedState>, headers: HeaderMap, Path(id): Path<String>) -> ApiResult<Response> {
    authorize(&state, &headers)?;
    let service = state.service()?;
    let id: i64 =
        id.parse().map_err(|_| ApiError::bad_request("invalid_id", format!("{:?} is not a job id", clip(&id))))?;
    let job = service.store.job(id).await?.ok_or_else(|| ApiError::not_found(format!("no job {id}")))?;
    Ok((StatusCode::OK, Json(JobView::from(&job))).into_response())
}

#[derive(Serialize)]
pub struct Deleted {
    pub panorama_id: i64,
    pub deleted: bool,
}

/// Tombstones a searchable panorama, or cancels one still queued for indexing.
pub async fn delete(
    State(state): State<SharedState>,
    headers: HeaderMap,
    Path(id): Path<String>,
) -> ApiResult<Json<Deleted>> {
    authorize(&state, &headers)?;
    let service = state.service()?;
    let id: i64 =
        id.parse().map_err(|_| ApiError::bad_request("invalid_id", format!("{:?} is not a panorama id", clip(&id))))?;
    // The job first: once it is cancelled its panorama cannot commit (the store checks in the
    // commit's transaction), and one that committed before is tombstoned next. The other way round,
    // a commit between the two would stay searchable after `deleted: true`.
    let cancelled = service.store.cancel_queued(id).await?;
    if service.store.delete(id).await? || cancelled {
        return Ok(Json(Deleted { panorama_id: id, deleted: true }));
    }
    Err(ApiError::not_found(format!("no panorama {id}")))
}
