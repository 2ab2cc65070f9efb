//! Operations: liveness, readiness and Prometheus metrics.

use axum::Json;
use axum::extract::State;
use axum::http::header;
use axum::response::IntoResponse;
use serde_json::{Value, json};

use super::metrics::Gauges;
use super::{ApiResult, SharedState};

/// Alive: the process answers. Says nothing of the gallery.
pub async fn healthz() -> Json<Value> {
    Json(json!({"status": "ok"}))
}

/// Ready: the gallery and the encoder are loaded, so searches will be answered.
pub async fn readyz(State(state): State<SharedState>) -> ApiResult<Json<Value>> {
    let service = state.service()?;
    let snapshot = service.gallery.snapshot();
    Ok(Json(json!({
        "status": "ready",
        "panoramas": snapshot.panorama_count(),
        "windows": snapshot.live_window_count(),
        "encoder": service.encoder.id().0,
    })))
}

pub async fn metrics(State(state): State<SharedState>) -> impl IntoResponse {
    let mut gauges = Gauges {
        queue_depth: state.pool.depth(),
        queue_capacity: state.pool.capacity(),
        service_s: state.pool.service_time().ewma_s,
        wait_budget_s: state.pool.budget_s().unwrap_or(0.0),
        panoramas: 0,
        windows: 0,
        segments: 0,
        indexing_backlog: 0,
        ready: false,
    };
    if let Ok(service) = state.service() {
        let snapshot = service.gallery.snapshot();
        gauges.ready = true;
        gauges.panoramas = snapshot.panorama_count();
        gauges.windows = snapshot.live_window_count();
        gauges.segments = snapshot.segment_count();
        if !state.config.read_only {
            gauges.indexing_backlog = service.gallery.queued_job_count().await.unwrap_or(-1);
        }
    }
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4; charset=utf-8")], state.metrics.render(&gauges))
}
