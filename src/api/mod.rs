//! The HTTP service (axum on tokio): localization for mobile apps, ingest for map providers, read
//! routes for the web page, and the operations endpoints.
//!
//! Shape: one [`AppState`] behind an `Arc`; typed handlers that return [`ApiError`] on failure; CPU
//! work (decoding, encoding, rendering) on the bounded [`pool::EncodePool`], never on the runtime;
//! searches on the gallery's current snapshot, so reads take no lock. The listener opens at once and
//! `/readyz` turns ready when the gallery and the encoder are loaded.

pub mod admin;
mod drain;
pub mod error;
pub mod ingest;
pub mod localize;
pub mod metrics;
pub mod ops;
pub mod panoramas;
pub mod pool;
pub mod upload;
pub mod web;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use anyhow::Context;
use axum::Router;
use axum::extract::{DefaultBodyLimit, MatchedPath, Request, State};
use axum::http::{Method, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{MethodRouter, delete, get, post};
use candle_core::Device;
use tokio::sync::Notify;

pub use error::{ApiError, ApiResult};

use crate::encoder::{Encoder, EncoderConfig, preprocess};
use crate::gallery::{Access, Gallery};
use crate::search::confidence::Calibration;

/// Everything `panoloc serve` is configured with (flags and `PANOLOC_*` variables).
#[derive(Debug, Clone)]
pub struct ServeConfig {
    pub gallery_dir: PathBuf,
    pub addr: SocketAddr,
    /// Bearer token of the admin routes; None disables them.
    pub admin_token: Option<String>,
    /// Serve searches only: no admin routes, and the gallery opened read-only beside its writer.
    pub read_only: bool,
    pub encode_workers: usize,
    /// Requests waiting for the encode pool before it answers 503.
    pub queue_depth: usize,
    /// Largest `POST /v1/localize` body.
    pub max_query_bytes: usize,
    /// Largest admin upload.
    pub max_upload_bytes: usize,
    pub max_query_pixels: u64,
    pub max_panorama_pixels: u64,
    pub request_timeout: Duration,
    pub ef: usize,
    pub ann_k: usize,
    /// Hits re-ranked by local matches (0: off; also off for a gallery without local features).
    pub rerank: usize,
    pub seal_threshold: usize,
}

impl ServeConfig {
    pub fn new(gallery_dir: PathBuf, addr: SocketAddr) -> Self {
        Self {
            gallery_dir,
            addr,
            admin_token: None,
            read_only: false,
            encode_workers: 1,
            queue_depth: 16,
            max_query_bytes: 16 << 20,
            max_upload_bytes: 128 << 20,
            max_query_pixels: 50_000_000,
            max_panorama_pixels: preprocess::DEFAULT_MAX_PIXELS,
            request_timeout: Duration::from_secs(30),
            ef: crate::search::SearchParams::default().ef,
            ann_k: crate::search::SearchParams::default().ann_k,
            rerank: crate::rerank::RerankParams::DEFAULT_K,
            seal_threshold: crate::gallery::DEFAULT_SEAL_THRESHOLD,
        }
    }
}

/// What exists once loading has finished.
pub struct Service {
    pub gallery: Gallery,
    pub encoder: Arc<Encoder>,
    pub calibration: Option<Calibration>,
    /// Re-ranking by local matches, when on and the gallery stores them.
    pub reranker: Option<crate::rerank::Reranker>,
    /// The gallery encodes band windows from one shared feature map.
    pub shared_map: bool,
    /// Wakes the ingest worker.
    pub ingest_wakeup: Notify,
    /// Sends each finished job id (for `?wait=true`).
    pub job_finished: tokio::sync::broadcast::Sender<i64>,
}

pub struct AppState {
    pub config: ServeConfig,
    pub pool: pool::EncodePool,
    pub metrics: metrics::Metrics,
    service: OnceLock<Arc<Service>>,
}

impl AppState {
    pub fn new(config: ServeConfig) -> Self {
        let pool = pool::EncodePool::new(config.encode_workers, config.queue_depth);
        Self { config, pool, metrics: metrics::Metrics::default(), service: OnceLock::new() }
    }

    /// The loaded service, or 503 while loading.
    pub fn service(&self) -> ApiResult<Arc<Service>> {
        self.service.get().cloned().ok_or_else(|| {
            let mut e = ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "not_ready", "the gallery is still loading");
            e.retry_after = Some(1);
            e
        })
    }

    pub fn is_ready(&self) -> bool {
        self.service.get().is_some()
    }
}

pub type SharedState = Arc<AppState>;

/// Every route: method, path, handler. The router is built from this table and `routes()` lists
/// it, so the test that compares `openapi.yaml` with the served routes compares the real thing.
fn route_table(config: &ServeConfig) -> Vec<(&'static str, &'static str, MethodRouter<SharedState>)> {
    let query_limit = DefaultBodyLimit::max(config.max_query_bytes);
    let upload_limit = DefaultBodyLimit::max(config.max_upload_bytes);
    vec![
        ("GET", "/", get(web::index)),
        ("GET", "/app.js", get(web::script)),
        ("GET", "/style.css", get(web::style)),
        ("GET", "/healthz", get(ops::healthz)),
        ("GET", "/readyz", get(ops::readyz)),
        ("GET", "/metrics", get(ops::metrics)),
        ("POST", "/v1/localize", post(localize::localize).layer(query_limit)),
        ("GET", "/v1/panoramas", get(panoramas::list)),
        ("GET", "/v1/panoramas/{id}", get(panoramas::get_one)),
        ("GET", "/v1/panoramas/{id}/image", get(panoramas::image)),
        ("POST", "/v1/admin/panoramas", post(admin::ingest).layer(upload_limit)),
        ("DELETE", "/v1/admin/panoramas/{id}", delete(admin::delete)),
        ("GET", "/v1/admin/jobs/{id}", get(admin::job)),
    ]
}

/// (method, path) of every served route.
pub fn routes() -> Vec<(&'static str, &'static str)> {
    let config = ServeConfig::new(PathBuf::new(), SocketAddr::from(([127, 0, 0, 1], 0)));
    route_table(&config).into_iter().map(|(method, path, _)| (method, path)).collect()
}

pub fn router(state: SharedState) -> Router {
    let mut router = Router::new();
    for (_, path, handler) in route_table(&state.config) {
        // Each path appears once: axum panics on a duplicate, so a slip fails at start-up.
        router = router.route(path, handler);
    }
    router
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(middleware::from_fn_with_state(Arc::clone(&state), guard))
        .with_state(state)
}

async fn not_found(method: Method, uri: axum::http::Uri) -> ApiError {
    ApiError::not_found(format!("no route for {method} {}", uri.path()))
}

async fn method_not_allowed(method: Method, uri: axum::http::Uri) -> ApiError {
    ApiError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        "method_not_allowed",
        format!("{method} is not allowed on {}", uri.path()),
    )
}

/// Runs each request in its own task, so a panic becomes a JSON 500 rather than a dropped
/// connection; bounds its time; records its latency; logs it; drains what the handler left of the
/// body, so an early answer is read rather than reset.
async fn guard(State(state): State<SharedState>, request: Request, next: Next) -> Response {
    let route = request.extensions().get::<MatchedPath>().map_or("unmatched", |m| m.as_str()).to_string();
    let method = request.method().clone();
    let start = Instant::now();
    let (request, leftover) = drain::tap(request);
    let task = tokio::spawn(next.run(request));
    let abort = task.abort_handle();
    let response = match tokio::time::timeout(state.config.request_timeout, task).await {
        Ok(Ok(response)) => response,
        Ok(Err(join)) => {
            tracing::error!(%route, error = %join, "request handler panicked");
            ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", "internal error; see the server log")
                .into_response()
        }
        Err(_) => {
            abort.abort();
            let mut e = ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "timeout", "the request took too long");
            e.retry_after = Some(1);
            e.into_response()
        }
    };
    let elapsed = start.elapsed();
    let status = response.status().as_u16();
    state.metrics.observe(&route, status, elapsed);
    tracing::info!(%method, %route, status, ms = elapsed.as_secs_f64() * 1e3, "request");
    let drained = leftover.drain().await;
    if drained > 0 {
        tracing::debug!(%route, status, drained, "read the unread rest of the body before answering");
    }
    response
}

/// Opens the gallery and loads its encoder (the slow part of starting).
async fn load(config: &ServeConfig) -> anyhow::Result<Service> {
    let access = if config.read_only { Access::ReadOnly } else { Access::Write };
    let mut gallery = Gallery::open(&config.gallery_dir, access, None).await?;
    gallery.set_seal_threshold(config.seal_threshold);
    let encoder_config = EncoderConfig::from_id(&gallery.config().encoder)?;
    let encoder = tokio::task::spawn_blocking(move || Encoder::load(encoder_config, &Device::Cpu))
        .await
        .context("loading the encoder")??;
    let calibration = gallery.calibration().await?;
    let reranker = crate::rerank::Reranker::open(
        gallery.dir(),
        &gallery.config().encoder,
        crate::rerank::RerankParams::with_k(config.rerank),
    )?;
    let shared_map = gallery.catalog().meta("window_encoding").await?.as_deref() == Some("shared-map");
    Ok(Service {
        gallery,
        encoder: Arc::new(encoder),
        calibration,
        reranker,
        shared_map,
        ingest_wakeup: Notify::new(),
        job_finished: tokio::sync::broadcast::channel(64).0,
    })
}

/// Serves until SIGTERM or Ctrl-C, then drains in-flight requests and stops the ingest worker
/// after its current job (queued jobs resume at the next start).
pub async fn serve(config: ServeConfig) -> anyhow::Result<()> {
    let listener =
        tokio::net::TcpListener::bind(config.addr).await.with_context(|| format!("binding {}", config.addr))?;
    let local = listener.local_addr()?;
    let state = Arc::new(AppState::new(config));
    let app = router(Arc::clone(&state));
    tracing::info!(addr = %local, gallery = %state.config.gallery_dir.display(), "listening; loading the gallery");
    // Printed on stdout for scripts and tests that asked for port 0.
    println!("listening on http://{local}");

    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let loader = {
        let state = Arc::clone(&state);
        let stop_rx = stop_rx.clone();
        tokio::spawn(async move {
            let start = Instant::now();
            let service = Arc::new(load(&state.config).await?);
            let snapshot = service.gallery.snapshot();
            tracing::info!(
                panoramas = snapshot.panorama_count(),
                windows = snapshot.live_window_count(),
                encoder = %service.encoder.id(),
                calibrated = service.calibration.is_some(),
                seconds = start.elapsed().as_secs_f64(),
                "ready"
            );
            let _ = state.service.set(Arc::clone(&service));
            if state.config.read_only {
                let mut stop_rx = stop_rx;
                let _ = stop_rx.wait_for(|stop| *stop).await;
            } else {
                ingest::run_worker(service, state.config.max_panorama_pixels, stop_rx).await;
            }
            anyhow::Ok(())
        })
    };
    let server = axum::serve(listener, app).with_graceful_shutdown(shutdown_signal());
    tokio::pin!(loader);
    let mut loader_done = false;
    tokio::select! {
        served = server => served.context("serving")?,
        loaded = &mut loader => {
            loader_done = true;
            // Before a stop, the loader only returns when loading failed.
            loaded.context("the loader panicked")?.context("loading the gallery")?;
        }
    }
    let _ = stop_tx.send(true);
    if let Some(service) = state.service.get() {
        service.ingest_wakeup.notify_one();
    }
    if !loader_done {
        match tokio::time::timeout(Duration::from_secs(30), &mut loader).await {
            Ok(result) => result.context("the ingest worker panicked")??,
            Err(_) => tracing::warn!("the ingest worker did not stop within 30 s"),
        }
    }
    tracing::info!("stopped");
    Ok(())
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        if let Ok(mut s) = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            s.recv().await;
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
    tracing::info!("shutting down: finishing in-flight requests");
}
