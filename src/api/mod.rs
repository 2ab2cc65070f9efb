//! The HTTP service (axum on tokio): localization for mobile apps, ingest for map providers, read
//! routes for the web page, and the operations endpoints.
//!
//! Shape: one [`AppState`] behind an `Arc`; typed handlers that return [`ApiError`] on failure; CPU
//! work (decoding, encoding) on the bounded [`pool::EncodePool`], photos costly to decode and image
//! renders on pools of their own at low priority, never on the runtime;
//! searches on the gallery's current snapshot, so reads take no lock. The listener opens at once and
//! `/readyz` turns ready when the gallery and the encoder are loaded.

pub mod admin;
pub mod body_limits;
pub mod conn;
mod drain;
pub mod error;
pub mod ingest;
mod loader;
pub mod localize;
pub mod memory;
pub mod metrics;
pub mod ops;
pub mod panoramas;
mod part_headers;
pub mod pool;
pub mod rate_limit;
pub mod renditions;
pub mod store;
pub mod upload;
pub mod web;

/// OS niceness of the server's runtime threads (request handling and I/O): under a flood of cheap
/// requests (cached images, bodies refused at once) the encode pool's threads, at 0, keep most of
/// the CPU for the photos already admitted; idle CPU goes to requests all the same. Measured in
/// docs/RELIABILITY.md ("Under attack").
pub const RUNTIME_NICENESS: i32 = 10;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use anyhow::Context;
use axum::Router;
use axum::extract::{DefaultBodyLimit, MatchedPath, Request, State};
use axum::http::{HeaderValue, Method, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{MethodRouter, delete, get, post};
use tokio::sync::Notify;
use tower_http::catch_panic::CatchPanicLayer;
use tower_http::limit::RequestBodyLimitLayer;

pub use error::{ApiError, ApiResult};

use crate::encoder::{Encoder, preprocess};
use crate::gallery::{Access, Gallery, Store, StoreView};
use crate::search::confidence::Calibration;

/// Everything `panoloc serve` is configured with (flags and `PANOLOC_*` variables).
#[derive(Debug, Clone)]
pub struct ServeConfig {
    pub gallery_dir: PathBuf,
    /// A PostgreSQL + pgvector gallery (`postgres://...`) to serve instead of `gallery_dir`.
    pub database_url: Option<String>,
    pub addr: SocketAddr,
    /// Bearer token of the admin routes; None disables them.
    pub admin_token: Option<String>,
    /// Serve searches only: no admin routes, and the gallery opened read-only beside its writer.
    pub read_only: bool,
    pub encode_workers: usize,
    /// Threads that render images (thumbnails, window views), at low OS priority and with
    /// places of their own, so renders never take a photo's.
    pub render_workers: usize,
    /// Requests waiting for the encode pool before it answers 503 (the hard cap).
    pub queue_depth: usize,
    /// A photo is admitted while its expected wait fits this; None: 3x the measured unloaded
    /// service time (`pool::WaitBudget::Auto`).
    pub max_wait: Option<Duration>,
    /// `POST /v1/localize` requests a minute per client address (0: no limit), and the burst.
    pub rate_limit_per_minute: u32,
    pub rate_limit_burst: u32,
    /// Reverse proxies whose `X-Forwarded-For` names the client (for the rate limit); empty: none.
    pub trusted_proxies: Vec<std::net::IpAddr>,
    /// Origins a browser may call the API from (CORS); empty: none but the page's own.
    pub cors_origins: Vec<String>,
    /// Largest `POST /v1/localize` body.
    pub max_query_bytes: usize,
    /// Largest admin upload.
    pub max_upload_bytes: usize,
    pub max_query_pixels: u64,
    /// A photo whose decoded samples would pass this many bytes is localized on the heavy lane
    /// ([`AppState::heavy`]), never on the encode pool.
    pub heavy_photo_bytes: u64,
    pub max_panorama_pixels: u64,
    pub request_timeout: Duration,
    /// A request head must be complete within this (hyper's header read timeout).
    pub header_read_timeout: Duration,
    /// A request body must arrive within this of its head (else 408 `body_timeout`).
    pub body_read_timeout: Duration,
    /// Bytes a second a body must average once [`BODY_GRACE`] has passed (else 408 `body_too_slow`; 0: no pace).
    pub min_body_rate: u64,
    /// Bytes that all request bodies in memory may hold together (past it 503 `overloaded`).
    pub body_memory: usize,
    /// Bytes a second a client must read a response at, while the server waits on it (0: no pace).
    pub min_send_rate: u64,
    /// A connection with no request in flight that moves no byte for this long is closed.
    pub idle_timeout: Duration,
    /// Open connections; past it a new one is answered 503 `too_many_connections`.
    pub max_connections: usize,
    /// On SIGTERM, how long in-flight requests get before their connections are dropped.
    pub shutdown_timeout: Duration,
    pub ef: usize,
    pub ann_k: usize,
    /// Hits re-ranked by local matches (0: off; also off for a gallery without local features).
    pub rerank: usize,
    pub seal_threshold: usize,
    /// With `read_only`: how often to look for the writer's new commits (zero: never).
    pub follow_interval: Duration,
    /// How long a claimed ingest job is held against other nodes sharing the database before it
    /// may pass to another; renewed every third of it while the job is indexed.
    pub job_lease: Duration,
    /// The trained head (`serve --head`) the gallery must have been built with; the server
    /// refuses to start on a gallery that names none or another.
    pub head: Option<crate::encoder::trained::Trained>,
}

impl ServeConfig {
    pub fn new(gallery_dir: PathBuf, addr: SocketAddr) -> Self {
        Self {
            gallery_dir,
            database_url: None,
            addr,
            admin_token: None,
            read_only: false,
            encode_workers: 1,
            render_workers: 1,
            queue_depth: 16,
            max_wait: None,
            rate_limit_per_minute: 0,
            rate_limit_burst: 5,
            trusted_proxies: Vec::new(),
            cors_origins: Vec::new(),
            max_query_bytes: 16 << 20,
            max_upload_bytes: 128 << 20,
            max_query_pixels: 50_000_000,
            heavy_photo_bytes: localize::HEAVY_PHOTO_BYTES,
            max_panorama_pixels: preprocess::DEFAULT_MAX_PIXELS,
            request_timeout: Duration::from_secs(30),
            header_read_timeout: Duration::from_secs(10),
            body_read_timeout: Duration::from_secs(60),
            min_body_rate: 8 << 10,
            body_memory: 512 << 20,
            min_send_rate: 8 << 10,
            idle_timeout: Duration::from_secs(5),
            max_connections: 1024,
            shutdown_timeout: Duration::from_secs(20),
            ef: crate::search::SearchParams::default().ef,
            ann_k: crate::search::SearchParams::default().ann_k,
            rerank: crate::rerank::RerankParams::DEFAULT_K,
            seal_threshold: crate::gallery::DEFAULT_SEAL_THRESHOLD,
            follow_interval: Duration::from_secs(1),
            job_lease: ingest::JOB_LEASE,
            head: None,
        }
    }
}

/// How long a body may lag behind `min_body_rate` at its start: a phone's radio waking, slow start.
pub const BODY_GRACE: Duration = Duration::from_secs(5);

/// What exists once loading has finished.
pub struct Service {
    pub store: store::ServedStore,
    pub encoder: Arc<Encoder>,
    pub calibration: Option<Calibration>,
    /// Re-ranking by local matches, when on and the gallery stores them.
    pub reranker: Option<crate::rerank::Reranker>,
    /// The codec of the gallery's local features, when it kept them at start (either store):
    /// uploads get theirs too.
    pub local_features: Option<crate::rerank::codec::LocalCodec>,
    /// The gallery encodes band windows from one shared feature map.
    pub shared_map: bool,
    /// Wakes the ingest worker.
    pub ingest_wakeup: Notify,
    /// Sends each finished job id (for `?wait=true`).
    pub job_finished: tokio::sync::broadcast::Sender<i64>,
    /// The last ingest write (an upload, or the worker's commit) met a full disk and none has
    /// succeeded since: `/readyz` says so.
    pub disk_full: AtomicBool,
}

pub struct AppState {
    pub config: ServeConfig,
    pub pool: pool::EncodePool,
    /// Photos costly to decode (over `heavy_photo_bytes`), whole jobs on a pool of their own at low
    /// priority: a flood of them takes neither the encode pool's places nor much of its CPU.
    pub heavy: pool::EncodePool,
    /// Image renders' own pool (low priority; full: the image route answers 503).
    pub renders: pool::EncodePool,
    /// Rendered JPEGs, by ETag.
    pub rendered: renditions::RenderCache,
    pub metrics: metrics::Metrics,
    pub rate_limit: Option<rate_limit::ClientLimiter>,
    service: OnceLock<Arc<Service>>,
    /// Loading waits for the database (down when the node started): requests are answered 503
    /// `store_unavailable`, as a loaded node's are while its database is away.
    waiting_for_store: AtomicBool,
}

impl AppState {
    pub fn new(config: ServeConfig) -> Self {
        let budget = config.max_wait.map_or(pool::WaitBudget::Auto, pool::WaitBudget::Fixed);
        let pool = pool::EncodePool::with_budget(config.encode_workers, config.queue_depth, budget);
        let renders = pool::EncodePool::background(
            "render",
            config.render_workers,
            renditions::RENDER_QUEUE,
            renditions::RENDER_NICENESS,
        );
        let heavy = pool::EncodePool::background(
            "heavy",
            localize::HEAVY_WORKERS,
            localize::HEAVY_QUEUE,
            localize::HEAVY_NICENESS,
        );
        let rate_limit = rate_limit::ClientLimiter::new(config.rate_limit_per_minute, config.rate_limit_burst);
        Self {
            config,
            pool,
            heavy,
            renders,
            rendered: renditions::RenderCache::new(renditions::CACHE_BYTES),
            metrics: metrics::Metrics::default(),
            rate_limit,
            service: OnceLock::new(),
            waiting_for_store: AtomicBool::new(false),
        }
    }

    /// The loaded service, or 503 while loading (`store_unavailable` while loading waits for the
    /// database).
    pub fn service(&self) -> ApiResult<Arc<Service>> {
        self.service.get().cloned().ok_or_else(|| {
            if self.waiting_for_store.load(Ordering::Relaxed) {
                return ApiError::store_unreachable();
            }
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
    // RequestBodyLimit refuses a declared Content-Length past the limit before a byte of the body
    // is read; DefaultBodyLimit is the limit axum's body readers (multipart) apply as they read.
    let query_limit =
        (RequestBodyLimitLayer::new(config.max_query_bytes), DefaultBodyLimit::max(config.max_query_bytes));
    let upload_limit =
        (RequestBodyLimitLayer::new(config.max_upload_bytes), DefaultBodyLimit::max(config.max_upload_bytes));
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
    let cors = cors_layer(&state.config.cors_origins);
    let mut router = Router::new();
    for (_, path, handler) in route_table(&state.config) {
        // Each path appears once: axum panics on a duplicate, so a slip fails at start-up.
        router = router.route(path, handler);
    }
    let router = router
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(CatchPanicLayer::custom(panic_response))
        .layer(middleware::map_response(json_errors))
        .layer(middleware::from_fn_with_state(Arc::clone(&state), guard));
    match cors {
        Some(cors) => router.layer(cors).with_state(state),
        None => router.with_state(state),
    }
}

/// CORS for the configured origins (`*`: any), read routes and localize only: admin calls stay
/// same-origin. None configured: no CORS headers, so browsers keep other sites out.
fn cors_layer(origins: &[String]) -> Option<tower_http::cors::CorsLayer> {
    use tower_http::cors::{AllowOrigin, CorsLayer};
    if origins.is_empty() {
        return None;
    }
    let allow = if origins.iter().any(|o| o == "*") {
        AllowOrigin::any()
    } else {
        AllowOrigin::list(origins.iter().filter_map(|o| HeaderValue::from_str(o).ok()))
    };
    Some(
        CorsLayer::new()
            .allow_origin(allow)
            .allow_methods([Method::GET, Method::POST])
            .allow_headers([header::CONTENT_TYPE])
            .expose_headers([header::RETRY_AFTER])
            .max_age(Duration::from_secs(600)),
    )
}

async fn not_found(method: Method, uri: axum::http::Uri) -> ApiError {
    ApiError::not_found(format!("no route for {method} {}", error::clip(uri.path())))
}

async fn method_not_allowed(method: Method, uri: axum::http::Uri) -> ApiError {
    ApiError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        "method_not_allowed",
        format!("{method} is not allowed on {}", error::clip(uri.path())),
    )
}

/// A panicking handler is a JSON 500 (tower-http's CatchPanic), not a dropped connection.
fn panic_response(payload: Box<dyn std::any::Any + Send + 'static>) -> Response {
    let what = payload
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_default();
    tracing::error!(panic = %what, "request handler panicked");
    ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", "internal error; see the server log").into_response()
}

/// Every error answer is the JSON error: the ones axum and tower-http make themselves (extractor
/// rejections such as a path id that is not UTF-8, a declared body past the limit) come as text,
/// and are rewritten here with a code for their status, keeping their headers.
async fn json_errors(response: Response) -> Response {
    let status = response.status();
    if !(status.is_client_error() || status.is_server_error()) {
        return response;
    }
    let is_json = response
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("application/json"));
    if is_json {
        return response;
    }
    let (parts, body) = response.into_parts();
    let text = axum::body::to_bytes(body, 4096).await.map(|b| String::from_utf8_lossy(&b).trim().to_string());
    // Rejections quote the client's text (a query string, a path segment): clipped, whole message.
    let message = match text {
        Ok(text) if !text.is_empty() => error::clip(&text),
        _ => status.canonical_reason().unwrap_or("error").to_string(),
    };
    let mut out = ApiError::new(status, error::code_for_status(status), message).into_response();
    for (name, value) in &parts.headers {
        if name != header::CONTENT_TYPE && name != header::CONTENT_LENGTH && !out.headers().contains_key(name) {
            out.headers_mut().insert(name.clone(), value.clone());
        }
    }
    out
}

/// Bounds each request's time (the body has its own deadline, so the handler's time counts after
/// it); records its latency; logs it; drains what the handler left of the body, so an early answer
/// is read rather than reset; answers a body cut short by its limits (`body_limits`) with why, and
/// closes its connection.
async fn guard(State(state): State<SharedState>, request: Request, next: Next) -> Response {
    let route = request.extensions().get::<MatchedPath>().map_or("unmatched", |m| m.as_str()).to_string();
    let method = request.method().clone();
    let body_cut = request.extensions().get::<body_limits::BodyCutFlag>().cloned().unwrap_or_default();
    let start = Instant::now();
    let (request, leftover) = drain::tap(request);
    let budget = state.config.request_timeout + state.config.body_read_timeout;
    let mut response = match tokio::time::timeout(budget, next.run(request)).await {
        Ok(response) => response,
        Err(_) => {
            let mut e = ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "timeout", "the request took too long");
            e.retry_after = Some(1);
            e.into_response()
        }
    };
    if let Some(cut) = body_cut.get() {
        response = body_cut_response(cut, &state.config);
    } else {
        let drained = leftover.drain().await;
        if drained > 0 {
            tracing::debug!(%route, drained, "read the unread rest of the body before answering");
        }
        if body_cut.get().is_some() {
            // The rest of the body broke a limit while it was drained: the answer stands, the connection goes.
            response.headers_mut().insert(header::CONNECTION, HeaderValue::from_static("close"));
        }
    }
    let elapsed = start.elapsed();
    let status = response.status().as_u16();
    state.metrics.observe(&route, status, elapsed);
    tracing::info!(%method, %route, status, ms = elapsed.as_secs_f64() * 1e3, "request");
    response
}

fn body_cut_response(cut: body_limits::BodyCut, config: &ServeConfig) -> Response {
    use body_limits::BodyCut;
    let error = match cut {
        BodyCut::TimedOut => ApiError::new(
            StatusCode::REQUEST_TIMEOUT,
            "body_timeout",
            format!("the request body did not arrive within {} s", config.body_read_timeout.as_secs_f64()),
        ),
        BodyCut::TooSlow => ApiError::new(
            StatusCode::REQUEST_TIMEOUT,
            "body_too_slow",
            format!(
                "the request body arrived slower than {} KiB/s (after the first {} s)",
                config.min_body_rate >> 10,
                BODY_GRACE.as_secs()
            ),
        ),
        BodyCut::OverBudget => ApiError::busy("the server holds too many request bodies in memory; retry shortly", 1),
    };
    let mut response = error.into_response();
    response.headers_mut().insert(header::CONNECTION, HeaderValue::from_static("close"));
    response
}

/// Serves until SIGTERM or Ctrl-C, then drains in-flight requests and stops the ingest worker
/// after its current job (queued jobs resume at the next start).
pub async fn serve(config: ServeConfig) -> anyhow::Result<()> {
    // Before "listening": a missing or unreadable gallery is an error that says what to do, not
    // a load failure after the port opened.
    if config.database_url.is_none() {
        let access = if config.read_only { Access::ReadOnly } else { Access::Write };
        Gallery::preflight(&config.gallery_dir, access).context("loading the gallery")?;
    }
    let listener =
        tokio::net::TcpListener::bind(config.addr).await.with_context(|| format!("binding {}", config.addr))?;
    let local = listener.local_addr()?;
    let state = Arc::new(AppState::new(config));
    let app = router(Arc::clone(&state));
    let gallery = match &state.config.database_url {
        Some(url) => crate::pgstore::redacted(url),
        None => state.config.gallery_dir.display().to_string(),
    };
    tracing::info!(addr = %local, %gallery, "listening; loading the gallery");
    // Printed on stdout for scripts and tests that asked for port 0.
    println!("listening on http://{local}");

    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let loader = {
        let state = Arc::clone(&state);
        let stop_rx = stop_rx.clone();
        tokio::spawn(async move {
            let start = Instant::now();
            let mut stop_wait = stop_rx.clone();
            let Some(service) = loader::load_when_reachable(&state, &mut stop_wait).await? else {
                return anyhow::Ok(());
            };
            let service = Arc::new(service);
            let snapshot = service.store.snapshot();
            tracing::info!(
                store = service.store.kind(),
                panoramas = snapshot.panorama_count(),
                windows = snapshot.live_window_count(),
                encoder = %service.encoder.id(),
                calibrated = service.calibration.is_some(),
                seconds = start.elapsed().as_secs_f64(),
                "ready"
            );
            let _ = state.service.set(Arc::clone(&service));
            if state.config.read_only {
                follow_the_writer(&service, state.config.follow_interval, stop_rx).await;
            } else {
                let merges = merge_in_background(&service, stop_rx.clone());
                let worker = ingest::run_worker(
                    Arc::clone(&service),
                    state.config.max_panorama_pixels,
                    state.config.job_lease,
                    stop_rx,
                );
                tokio::join!(worker, merges);
            }
            anyhow::Ok(())
        })
    };
    let limits = conn::ConnLimits {
        header_read_timeout: state.config.header_read_timeout,
        body: body_limits::BodyLimits {
            timeout: state.config.body_read_timeout,
            min_rate: state.config.min_body_rate,
            grace: BODY_GRACE,
        },
        body_memory: state.config.body_memory,
        idle_timeout: state.config.idle_timeout,
        min_send_rate: state.config.min_send_rate,
        max_connections: conn::fit_descriptor_limit(state.config.max_connections.max(1)),
        shutdown_timeout: state.config.shutdown_timeout,
    };
    let server = conn::serve(listener, app, limits, shutdown_signal());
    tokio::pin!(loader);
    let mut loader_done = false;
    tokio::select! {
        () = server => {},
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

/// How often the writer asks its merge policy whether segments should merge.
const MERGE_POLL: Duration = Duration::from_secs(5);

/// Merges segments while the policy picks some, beside the ingest worker (seals skip while a merge
/// runs, so indexing goes on). A stop abandons a merge in flight: nothing is committed until its
/// new segment is complete, and the files it leaves are swept at the next open.
async fn merge_in_background(service: &Service, mut stop: tokio::sync::watch::Receiver<bool>) {
    while !*stop.borrow() {
        let merged = tokio::select! {
            merged = service.store.merge_once() => merged,
            _ = stop.changed() => return,
        };
        match merged {
            Ok(true) => continue,
            Ok(false) => {}
            Err(err) => tracing::warn!(error = %format!("{err:#}"), "merging segments failed; retrying later"),
        }
        tokio::select! {
            _ = tokio::time::sleep(MERGE_POLL) => {}
            _ = stop.changed() => return,
        }
    }
}

/// A read-only server beside a writer on the same gallery: picks up each snapshot the writer
/// commits, every `interval` (zero: never).
async fn follow_the_writer(service: &Service, interval: Duration, mut stop: tokio::sync::watch::Receiver<bool>) {
    if interval.is_zero() {
        let _ = stop.wait_for(|stop| *stop).await;
        return;
    }
    while !*stop.borrow() {
        tokio::select! {
            _ = tokio::time::sleep(interval) => {}
            _ = stop.changed() => return,
        }
        match service.store.refresh().await {
            Ok(true) => {
                let view = service.store.snapshot();
                tracing::info!(
                    panoramas = view.panorama_count(),
                    segments = view.segment_count(),
                    "followed the writer"
                );
            }
            Ok(false) => {}
            Err(err) => tracing::warn!(error = %format!("{err:#}"), "reading the writer's changes failed; retrying"),
        }
    }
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
