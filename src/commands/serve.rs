//! `panoloc serve`: the HTTP service over one gallery (a directory, or `--database-url postgres://...`).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::Args;
use panoloc::api::{self, ServeConfig};

use super::embed::HeadArg;
use super::gallery_args::StoreArgs;

#[derive(Args)]
pub struct ServeArgs {
    /// The gallery: `--gallery DIR`, or `--database-url` (PANOLOC_DATABASE_URL) for a PostgreSQL +
    /// pgvector gallery that several nodes serve at once.
    #[command(flatten)]
    pub store: StoreArgs,
    /// Address to listen on (port 0 picks a free port, printed on stdout).
    #[arg(long, default_value = "127.0.0.1:8080", env = "PANOLOC_ADDR")]
    pub addr: SocketAddr,
    /// Bearer token of the admin routes; without one they are disabled. Give it in the environment
    /// (PANOLOC_ADMIN_TOKEN) or with --admin-token-file: as this flag it shows in the process list
    /// to every user of the machine, and the server logs a warning at start.
    #[arg(long, env = "PANOLOC_ADMIN_TOKEN", hide_env_values = true)]
    pub admin_token: Option<String>,
    /// A file that holds the admin token, read once at start (a trailing newline is trimmed): for
    /// secrets mounted as files (Docker, Kubernetes). Not with PANOLOC_ADMIN_TOKEN or --admin-token.
    #[arg(long, env = "PANOLOC_ADMIN_TOKEN_FILE", value_name = "PATH")]
    pub admin_token_file: Option<PathBuf>,
    /// Open the gallery read-only (beside another process that writes); no admin routes. It serves
    /// the gallery as it was at start: restart it to see later writes (over a database, other
    /// nodes' writes show within a second). PANOLOC_READ_ONLY takes
    /// 1/0, true/false, yes/no or on/off.
    #[arg(long, env = "PANOLOC_READ_ONLY", value_parser = super::env_bool::parse)]
    pub read_only: bool,
    /// Threads that decode and encode photos.
    #[arg(long, default_value_t = 1, env = "PANOLOC_ENCODE_WORKERS")]
    pub encode_workers: usize,
    /// Threads that render images for `GET /v1/panoramas/{id}/image` (thumbnails, window views),
    /// at low OS priority (nice 10) and with their own queue of 16: past it a render is answered
    /// 503 there, and a render never takes an encode thread's place.
    #[arg(long, default_value_t = 1, env = "PANOLOC_RENDER_WORKERS")]
    pub render_workers: usize,
    /// Requests that may wait for an encode thread, a hard cap; beyond it the server answers 503 at once.
    #[arg(long, default_value_t = 16, env = "PANOLOC_QUEUE_DEPTH")]
    pub queue_depth: usize,
    /// A photo is admitted while its expected wait (the requests ahead of it x the measured service
    /// time) fits this many ms, else 503 at once; default 3x the measured unloaded service time.
    #[arg(long, env = "PANOLOC_MAX_WAIT_MS")]
    pub max_wait_ms: Option<u64>,
    /// `POST /v1/localize` requests a minute per client IP, else 429 `rate_limited` (0, the
    /// default: no limit; clients behind one NAT or proxy share an address).
    #[arg(long, default_value_t = 0, env = "PANOLOC_RATE_LIMIT_PER_MINUTE")]
    pub rate_limit_per_minute: u32,
    /// Requests a client may send at once before the per-minute pace applies.
    #[arg(long, default_value_t = 5, env = "PANOLOC_RATE_LIMIT_BURST")]
    pub rate_limit_burst: u32,
    /// Addresses of reverse proxies in front of the server, comma-separated: from them the rate
    /// limit keys on the client `X-Forwarded-For` names (default none: the peer is the client).
    #[arg(long, value_delimiter = ',', env = "PANOLOC_TRUSTED_PROXIES")]
    pub trusted_proxy: Vec<std::net::IpAddr>,
    /// Origins a browser page may call the API from (CORS), comma-separated, `*` for any;
    /// default none (the served page is same-origin and needs none).
    #[arg(long, value_delimiter = ',', env = "PANOLOC_CORS_ORIGINS")]
    pub cors_origin: Vec<String>,
    /// Largest photo upload, MiB.
    #[arg(long, default_value_t = 16, env = "PANOLOC_MAX_QUERY_MB")]
    pub max_query_mb: usize,
    /// Largest panorama upload, MiB.
    #[arg(long, default_value_t = 128, env = "PANOLOC_MAX_UPLOAD_MB")]
    pub max_upload_mb: usize,
    /// Most pixels a photo may declare (decoded or not).
    #[arg(long, default_value_t = 50_000_000, env = "PANOLOC_MAX_QUERY_PIXELS")]
    pub max_query_pixels: u64,
    /// A photo that decodes to more than this many MiB (16-bit samples and alpha count; 48 is
    /// 16 Mpx of 8-bit RGB) is decoded and encoded on a lane of its own, one at a time at low OS
    /// priority (nice 10) with one waiting: a flood of such photos is answered 503 there and never
    /// takes the encode pool's places.
    #[arg(long, default_value_t = panoloc::api::localize::HEAVY_PHOTO_BYTES >> 20, env = "PANOLOC_HEAVY_PHOTO_MB")]
    pub heavy_photo_mb: u64,
    /// Most pixels an uploaded panorama may declare.
    #[arg(long, default_value_t = panoloc::encoder::preprocess::DEFAULT_MAX_PIXELS, env = "PANOLOC_MAX_PANORAMA_PIXELS")]
    pub max_panorama_pixels: u64,
    /// Seconds before a request is answered 503 (timeout).
    #[arg(long, default_value_t = 30, env = "PANOLOC_REQUEST_TIMEOUT_S")]
    pub request_timeout_s: u64,
    /// Seconds a client has to send a whole request head (from when the server starts waiting for it).
    #[arg(long, default_value_t = 10, env = "PANOLOC_HEADER_READ_TIMEOUT_S")]
    pub header_read_timeout_s: u64,
    /// Seconds a client has to send a request body once its head has arrived (else 408). A 2 MB
    /// photo over a 64 KB/s link takes 31 s.
    #[arg(long, default_value_t = 60, env = "PANOLOC_BODY_READ_TIMEOUT_S")]
    pub body_read_timeout_s: u64,
    /// KiB a second a request body must average after its first 5 s (else 408 `body_too_slow`);
    /// 0: no pace. A body read holds no place in the encode pool, only its connection and bytes.
    #[arg(long, default_value_t = 8, env = "PANOLOC_MIN_BODY_RATE_KIB")]
    pub min_body_rate_kib: u64,
    /// MiB that all request bodies being read or handled may hold together (past it 503 `overloaded`).
    #[arg(long, default_value_t = 512, env = "PANOLOC_BODY_MEMORY_MB")]
    pub body_memory_mb: usize,
    /// KiB a second a client must read a response at, measured over 10 s in which the server waited
    /// on it (else its connection is closed; a client that reads nothing for the idle timeout is too).
    #[arg(long, default_value_t = 8, env = "PANOLOC_MIN_SEND_RATE_KIB")]
    pub min_send_rate_kib: u64,
    /// Seconds a connection with no request in flight may stay silent before it is closed.
    #[arg(long, default_value_t = 5, env = "PANOLOC_IDLE_TIMEOUT_S")]
    pub idle_timeout_s: u64,
    /// Open connections; beyond it a new connection is answered 503 and closed.
    #[arg(long, default_value_t = 1024, env = "PANOLOC_MAX_CONNECTIONS")]
    pub max_connections: usize,
    /// Seconds in-flight requests get after SIGTERM before their connections are dropped.
    #[arg(long, default_value_t = 20, env = "PANOLOC_SHUTDOWN_TIMEOUT_S")]
    pub shutdown_timeout_s: u64,
    /// HNSW search breadth.
    #[arg(long, default_value_t = panoloc::search::SearchParams::default().ef, env = "PANOLOC_EF")]
    pub ef: usize,
    /// Windows asked of each segment's graph.
    #[arg(long, default_value_t = panoloc::search::SearchParams::default().ann_k, env = "PANOLOC_ANN_K")]
    pub ann_k: usize,
    /// Re-rank the top K panoramas by verified local matches (20, the default, measured best; 0:
    /// off; a gallery without stored local features is served without).
    #[arg(long, default_value_t = panoloc::rerank::RerankParams::DEFAULT_K, env = "PANOLOC_RERANK")]
    pub rerank: usize,
    /// Seal the head into a segment once it holds this many windows.
    #[arg(long, default_value_t = panoloc::gallery::DEFAULT_SEAL_THRESHOLD, env = "PANOLOC_SEAL_THRESHOLD")]
    pub seal_threshold: usize,
    /// With --read-only beside a writer on the same gallery directory: milliseconds between looks for
    /// the writer's new commits, which are then served (0: serve the gallery as it was at start).
    #[arg(long, default_value_t = 1000, env = "PANOLOC_FOLLOW_MS")]
    pub follow_ms: u64,
    /// Seconds a claimed ingest job is held against other nodes sharing the database (renewed every
    /// third of it while the job is indexed): how long a dead node's job waits for another node.
    /// From 0.1 to 86400.
    #[arg(long, default_value_t = api::ingest::JOB_LEASE.as_secs_f64(), env = "PANOLOC_JOB_LEASE_S")]
    pub job_lease_s: f64,
    #[command(flatten)]
    pub head: HeadArg,
}

impl ServeArgs {
    pub fn config(&self) -> anyhow::Result<ServeConfig> {
        for origin in &self.cors_origin {
            let origin = origin.trim();
            if origin != "*" && !origin.is_empty() && axum::http::HeaderValue::from_str(origin).is_err() {
                anyhow::bail!("--cors-origin {origin:?} is not a valid origin (e.g. https://app.example.com)");
            }
        }
        // Shorter than a renewal round trip, live jobs would pass between nodes; longer than a day,
        // a dead node's job waits past any use.
        if !(0.1..=86_400.0).contains(&self.job_lease_s) {
            anyhow::bail!("--job-lease-s {} must be from 0.1 to 86400 seconds", self.job_lease_s);
        }
        Ok(ServeConfig {
            admin_token: self.admin_token()?,
            read_only: self.read_only,
            encode_workers: self.encode_workers.max(1),
            render_workers: self.render_workers.max(1),
            queue_depth: self.queue_depth,
            max_wait: self.max_wait_ms.map(Duration::from_millis),
            rate_limit_per_minute: self.rate_limit_per_minute,
            rate_limit_burst: self.rate_limit_burst,
            trusted_proxies: self.trusted_proxy.clone(),
            cors_origins: self.cors_origin.iter().map(|o| o.trim().to_string()).filter(|o| !o.is_empty()).collect(),
            max_query_bytes: self.max_query_mb << 20,
            max_upload_bytes: self.max_upload_mb << 20,
            max_query_pixels: self.max_query_pixels,
            heavy_photo_bytes: self.heavy_photo_mb << 20,
            max_panorama_pixels: self.max_panorama_pixels,
            request_timeout: Duration::from_secs(self.request_timeout_s.max(1)),
            header_read_timeout: Duration::from_secs(self.header_read_timeout_s.max(1)),
            body_read_timeout: Duration::from_secs(self.body_read_timeout_s.max(1)),
            min_body_rate: self.min_body_rate_kib << 10,
            body_memory: self.body_memory_mb.max(1) << 20,
            min_send_rate: self.min_send_rate_kib << 10,
            idle_timeout: Duration::from_secs(self.idle_timeout_s.max(1)),
            max_connections: self.max_connections.max(1),
            shutdown_timeout: Duration::from_secs(self.shutdown_timeout_s),
            ef: self.ef,
            ann_k: self.ann_k,
            rerank: self.rerank,
            seal_threshold: self.seal_threshold.max(1),
            follow_interval: Duration::from_millis(self.follow_ms),
            job_lease: Duration::from_secs_f64(self.job_lease_s),
            head: self.head.install()?,
            database_url: self.store.database_url.clone().filter(|u| !u.is_empty()),
            ..ServeConfig::new(self.store.dir.gallery.clone(), self.addr)
        })
    }
}

impl ServeArgs {
    /// The admin token from the environment, the flag or the file; a warning when it came from
    /// the flag (clap fills the field from the variable too: a flag's value differs from it).
    fn admin_token(&self) -> anyhow::Result<Option<String>> {
        let token = self.admin_token.clone().filter(|t| !t.is_empty());
        let Some(path) = &self.admin_token_file else {
            if token.is_some() && std::env::var("PANOLOC_ADMIN_TOKEN").ok() != token {
                tracing::warn!(
                    "the admin token was given with --admin-token, which every user of this machine can read in \
                     the process list; set PANOLOC_ADMIN_TOKEN or use --admin-token-file instead"
                );
            }
            return Ok(token);
        };
        if token.is_some() {
            anyhow::bail!("give the admin token once: --admin-token-file, or PANOLOC_ADMIN_TOKEN (--admin-token)");
        }
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading the admin token file {}", path.display()))?;
        let token = text.strip_suffix('\n').map_or(text.as_str(), |t| t.strip_suffix('\r').unwrap_or(t));
        if token.is_empty() {
            anyhow::bail!("the admin token file {} is empty", path.display());
        }
        Ok(Some(token.to_string()))
    }
}

pub fn run(args: ServeArgs) -> anyhow::Result<()> {
    // Before the runtime's threads exist: RSS then follows what the server holds (api::memory).
    api::memory::return_large_frees_to_the_os();
    api::pool::start_compute_pools();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .on_thread_start(|| api::pool::lower_this_threads_priority(api::RUNTIME_NICENESS))
        .enable_all()
        .build()?;
    let served = runtime.block_on(api::serve(args.config()?));
    // A merge's graph build abandoned at the stop may run for minutes on a blocking thread; it has
    // committed nothing, and its files are swept at the next open, so it is not waited for.
    runtime.shutdown_timeout(Duration::from_secs(5));
    served
}
