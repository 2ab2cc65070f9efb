//! Operations: liveness, readiness and Prometheus metrics.

use std::time::Duration;

use axum::Json;
use axum::extract::State;
use axum::http::header;
use axum::response::IntoResponse;
use serde_json::{Value, json};

use super::metrics::Gauges;
use super::{ApiError, ApiResult, SharedState};
use crate::gallery::{Store, StoreView};

/// Alive: the process answers. Says nothing of the gallery.
pub async fn healthz() -> Json<Value> {
    Json(json!({"status": "ok"}))
}

/// How long `/readyz` waits for the store to answer: a probe must answer quickly, and a store slower
/// than this is as good as down for searches.
const PING_TIMEOUT: Duration = Duration::from_secs(2);

/// Ready: the gallery and the encoder are loaded and the store answers (a database may go away and
/// come back; each probe asks it again), so searches will be answered.
pub async fn readyz(State(state): State<SharedState>) -> ApiResult<Json<Value>> {
    let service = state.service()?;
    match tokio::time::timeout(PING_TIMEOUT, service.store.ping()).await {
        Ok(Ok(())) => {}
        Ok(Err(err)) => return Err(ApiError::store_unavailable(&err)),
        Err(_) => {
            let err = anyhow::anyhow!("the store did not answer within {} s", PING_TIMEOUT.as_secs());
            return Err(ApiError::store_unavailable(&err));
        }
    }
    let snapshot = service.store.snapshot();
    let ingest = if state.config.read_only {
        "read_only"
    } else if service.disk_full.load(std::sync::atomic::Ordering::Relaxed) {
        "disk_full"
    } else {
        "ready"
    };
    Ok(Json(json!({
        "status": "ready",
        "panoramas": snapshot.panorama_count(),
        "windows": snapshot.live_window_count(),
        "encoder": service.encoder.id().0,
        "ingest": ingest,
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
        let snapshot = service.store.snapshot();
        gauges.ready = true;
        gauges.panoramas = snapshot.panorama_count();
        gauges.windows = snapshot.live_window_count();
        gauges.segments = snapshot.segment_count();
        if !state.config.read_only {
            gauges.indexing_backlog = service.store.queued_job_count().await.unwrap_or(-1);
        }
    }
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4; charset=utf-8")], state.metrics.render(&gauges))
}
