//! The server's own accept loop over hyper's HTTP/1 connections: the limits that `axum::serve`
//! cannot set.
//!
//! - **Header read timeout** (hyper's, with a Tokio timer): a request head must be complete within
//!   it, counted from when the connection starts waiting for that head. A client that sends its
//!   header a byte a second is cut.
//! - **Idle timeout**: a connection with no request in flight that moves no byte for this long is
//!   closed (a kept-alive connection waits at most the shorter of the two for its next request).
//! - **Body limits** (`body_limits`): a request body must arrive within the body read timeout of
//!   its head, keep a minimum pace after a grace, and fit the memory budget of all bodies; past
//!   one of them its reads fail, the request gets a 408 (or 503 for the budget) and the connection
//!   is closed.
//! - **A stalled reader is cut**: a response the client does not read for the idle timeout, or
//!   reads slower than the minimum send rate over a [`SEND_WINDOW`], ends its connection.
//! - **Connection limit**: past it a new connection takes the place of the slowest connection that
//!   waits on its client (no request being handled, or a body still arriving; open at least
//!   [`EVICTABLE_AGE`]); with none such it is answered `503 too_many_connections` (with
//!   `Retry-After`) and closed. So clients that hold connections open without using them cannot
//!   keep others out, and descriptors never run out (the soft `RLIMIT_NOFILE` is raised to fit the
//!   limit, or the limit lowered to fit it).
//! - **Shutdown deadline**: on SIGTERM the listener closes, idle connections close, in-flight
//!   requests get this long to finish; what is left then is dropped.
//! - hyper's own answers to a malformed request (400, 414, 431, which it sends empty) are rewritten
//!   on their way out into the JSON error every other answer uses.

use std::future::Future;
use std::io;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll, ready};
use std::time::Duration;

use axum::Router;
use axum::body::Body;
use axum::http::{Request, StatusCode};
use hyper::body::Incoming;
use hyper_util::rt::{TokioIo, TokioTimer};
use tokio::io::{AsyncRead, AsyncWrite, AsyncWriteExt, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::Notify;
use tokio::time::{Instant, Sleep};
use tower::ServiceExt;

use super::body_limits::{Arriving, BodyCharge, BodyCutFlag, BodyLimits, BodyMemory, GuardedBody};

/// The connection-level limits (from [`super::ServeConfig`]).
#[derive(Debug, Clone, Copy)]
pub struct ConnLimits {
    pub header_read_timeout: Duration,
    pub body: BodyLimits,
    /// Bytes that all request bodies in memory may hold together.
    pub body_memory: usize,
    pub idle_timeout: Duration,
    /// Bytes a second a client must read a response at, over a [`SEND_WINDOW`] in which the server
    /// waited to write (0: no pace; a reader that reads nothing is still cut by the idle timeout).
    pub min_send_rate: u64,
    pub max_connections: usize,
    pub shutdown_timeout: Duration,
}

/// The span over which a slow reader's pace is measured.
pub const SEND_WINDOW: Duration = Duration::from_secs(10);
/// A connection younger than this is never cut to make room: a new client gets time to send.
pub const EVICTABLE_AGE: Duration = Duration::from_secs(1);

/// Largest request head hyper buffers (beyond it: 431); also bounds each connection's read buffer.
pub const MAX_HEAD_BYTES: usize = 128 << 10;
/// Refused connections being answered at once; beyond it a refused connection is just closed.
const MAX_REFUSING: usize = 64;

/// Accepts and serves connections until `shutdown` resolves, then drains them within the
/// shutdown deadline.
pub async fn serve(listener: TcpListener, app: Router, limits: ConnLimits, shutdown: impl Future<Output = ()>) {
    let mut http = hyper::server::conn::http1::Builder::new();
    http.timer(TokioTimer::new())
        .header_read_timeout(limits.header_read_timeout)
        .max_buf_size(MAX_HEAD_BYTES)
        .writev(false);
    let graceful = hyper_util::server::graceful::GracefulShutdown::new();
    let open = Arc::new(AtomicUsize::new(0));
    let refusing = Arc::new(AtomicUsize::new(0));
    let table = Arc::new(ConnTable::default());
    let body_memory = BodyMemory::new(limits.body_memory);
    tokio::pin!(shutdown);
    loop {
        let stream = tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok(accepted) => accepted,
                Err(e) => {
                    // EMFILE and friends: wait a little rather than spin; the connection stays queued.
                    tracing::warn!(error = %e, "accept failed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            () = &mut shutdown => break,
        };
        let (stream, peer) = stream;
        let _ = stream.set_nodelay(true);
        let slot = match Slot::take(&open, limits.max_connections) {
            Some(slot) => slot,
            None => match table.evict_slowest() {
                // The victim's slot comes back as its task ends, moments from now.
                Some(()) => Slot::force(&open),
                None => {
                    refuse(stream, &refusing);
                    continue;
                }
            },
        };
        let watch = table.open();
        let io = TokioIo::new(ConnIo::new(stream, Arc::clone(&watch), limits.idle_timeout, limits.min_send_rate));
        let app = app.clone();
        let (body_limits, body_memory) = (limits.body, Arc::clone(&body_memory));
        let conn = Arc::clone(&watch);
        let service = hyper::service::service_fn(move |request: Request<Incoming>| {
            let in_flight = InFlight::begin(&conn);
            let flag = BodyCutFlag::default();
            let charge = BodyCharge::new(&body_memory);
            let (mut parts, body) = request.into_parts();
            parts.extensions.insert(flag.clone());
            // The peer, for per-client rate limiting.
            parts.extensions.insert(axum::extract::ConnectInfo(peer));
            let arriving = (!hyper::body::Body::is_end_stream(&body)).then(|| Arriving::begin(&conn.receiving));
            let body = Body::new(GuardedBody::new(body, body_limits, flag, Arc::clone(&charge), arriving));
            let response = app.clone().oneshot(Request::from_parts(parts, body));
            async move {
                let response = response.await;
                drop((in_flight, charge));
                response
            }
        });
        let connection = graceful.watch(http.serve_connection(io, service));
        let table = Arc::clone(&table);
        tokio::spawn(async move {
            tokio::select! {
                ended = connection => if let Err(e) = ended {
                    tracing::debug!(error = %e, "connection ended with an error");
                },
                () = watch.evict.notified() => tracing::debug!("connection cut to make room for a new one"),
            }
            table.close(&watch);
            drop(slot);
        });
    }
    drop(listener);
    let open_now = open.load(Ordering::SeqCst);
    tracing::info!(connections = open_now, "listener closed; draining connections");
    if tokio::time::timeout(limits.shutdown_timeout, graceful.shutdown()).await.is_err() {
        tracing::warn!(
            connections = open.load(Ordering::SeqCst),
            seconds = limits.shutdown_timeout.as_secs_f64(),
            "connections still open at the shutdown deadline; dropping them"
        );
    }
}

/// One open connection, counted against the limit until dropped.
struct Slot(Arc<AtomicUsize>);

impl Slot {
    fn take(open: &Arc<AtomicUsize>, limit: usize) -> Option<Self> {
        open.fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| (n < limit).then_some(n + 1)).ok()?;
        Some(Self(Arc::clone(open)))
    }

    /// A slot past the limit, for a connection that takes an evicted one's place.
    fn force(open: &Arc<AtomicUsize>) -> Self {
        open.fetch_add(1, Ordering::SeqCst);
        Self(Arc::clone(open))
    }
}

impl Drop for Slot {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

/// What the accept loop knows of one open connection, to choose whom to cut when it is full.
#[derive(Debug)]
pub struct ConnWatch {
    id: u64,
    opened: Instant,
    /// Bytes read and written.
    moved: AtomicU64,
    /// Requests in flight (the connection is not idle while one is).
    activity: AtomicUsize,
    /// Request bodies still arriving.
    receiving: Arc<AtomicUsize>,
    evicted: AtomicBool,
    evict: Notify,
}

impl ConnWatch {
    /// Waits on its client: no request being handled, or a body still arriving.
    fn waits_on_client(&self) -> bool {
        self.activity.load(Ordering::SeqCst) == 0 || self.receiving.load(Ordering::SeqCst) > 0
    }

    fn bytes_per_s(&self, now: Instant) -> f64 {
        self.moved.load(Ordering::SeqCst) as f64 / now.duration_since(self.opened).as_secs_f64().max(1e-3)
    }
}

/// Every open connection. Locked on accept and close only, never on a request's path.
#[derive(Default)]
struct ConnTable {
    conns: Mutex<std::collections::HashMap<u64, Arc<ConnWatch>>>,
    next_id: AtomicU64,
}

impl ConnTable {
    fn open(&self) -> Arc<ConnWatch> {
        let watch = Arc::new(ConnWatch {
            id: self.next_id.fetch_add(1, Ordering::Relaxed),
            opened: Instant::now(),
            moved: AtomicU64::new(0),
            activity: AtomicUsize::new(0),
            receiving: Arc::default(),
            evicted: AtomicBool::new(false),
            evict: Notify::new(),
        });
        self.conns.lock().expect("connection table").insert(watch.id, Arc::clone(&watch));
        watch
    }

    fn close(&self, watch: &ConnWatch) {
        self.conns.lock().expect("connection table").remove(&watch.id);
    }

    /// Tells the slowest connection that waits on its client, open for at least [`EVICTABLE_AGE`],
    /// to close; None when there is no such connection.
    fn evict_slowest(&self) -> Option<()> {
        let now = Instant::now();
        let conns = self.conns.lock().expect("connection table");
        let victim = conns
            .values()
            .filter(|c| !c.evicted.load(Ordering::SeqCst))
            .filter(|c| now.duration_since(c.opened) >= EVICTABLE_AGE && c.waits_on_client())
            .min_by(|a, b| a.bytes_per_s(now).total_cmp(&b.bytes_per_s(now)))?;
        victim.evicted.store(true, Ordering::SeqCst);
        victim.evict.notify_one();
        tracing::info!(
            seconds_open = now.duration_since(victim.opened).as_secs_f64(),
            bytes_per_s = victim.bytes_per_s(now),
            "connection limit reached; cutting the slowest waiting connection"
        );
        Some(())
    }
}

/// A request being handled on a connection.
struct InFlight(Arc<ConnWatch>);

impl InFlight {
    fn begin(conn: &Arc<ConnWatch>) -> Self {
        conn.activity.fetch_add(1, Ordering::SeqCst);
        Self(Arc::clone(conn))
    }
}

impl Drop for InFlight {
    fn drop(&mut self) {
        self.0.activity.fetch_sub(1, Ordering::SeqCst);
    }
}

/// Answers a connection over the limit with a JSON 503 and closes it, reading (briefly, a bounded
/// amount) what the client sent first, so the answer is not lost to a reset.
fn refuse(mut stream: TcpStream, refusing: &Arc<AtomicUsize>) {
    let Some(slot) = Slot::take(refusing, MAX_REFUSING) else {
        return;
    };
    tracing::warn!("connection limit reached; refusing a connection");
    tokio::spawn(async move {
        let body = error_json("too_many_connections", "the server has too many open connections; retry shortly");
        let response = format!(
            "HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/json\r\ncontent-length: {}\r\nretry-after: 1\r\nconnection: close\r\n\r\n{body}",
            body.len()
        );
        let _ = tokio::time::timeout(Duration::from_secs(1), async {
            stream.write_all(response.as_bytes()).await?;
            stream.shutdown().await?;
            let mut sink = [0u8; 4096];
            let mut read = 0;
            while read < 64 << 10 {
                match tokio::io::AsyncReadExt::read(&mut stream, &mut sink).await? {
                    0 => break,
                    n => read += n,
                }
            }
            io::Result::Ok(())
        })
        .await;
        drop(slot);
    });
}

fn error_json(code: &str, message: &str) -> String {
    serde_json::json!({ "error": { "code": code, "message": message } }).to_string()
}

/// The socket under hyper: closes the connection when it has been idle too long, and turns hyper's
/// empty parse-error answers into JSON ones.
struct ConnIo {
    inner: TcpStream,
    conn: Arc<ConnWatch>,
    idle: Duration,
    idle_deadline: Pin<Box<Sleep>>,
    send: SendPace,
    /// A rewritten answer still to be written (and how much of it is written).
    pending: Vec<u8>,
    written: usize,
}

impl ConnIo {
    fn new(inner: TcpStream, conn: Arc<ConnWatch>, idle: Duration, min_send_rate: u64) -> Self {
        Self {
            inner,
            conn,
            idle,
            idle_deadline: Box::pin(tokio::time::sleep(idle)),
            send: SendPace::new(idle, min_send_rate),
            pending: Vec::new(),
            written: 0,
        }
    }

    fn touch(&mut self, bytes: usize) {
        self.idle_deadline.as_mut().reset(Instant::now() + self.idle);
        self.conn.moved.fetch_add(bytes as u64, Ordering::Relaxed);
    }

    fn poll_pending(&mut self, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        while self.written < self.pending.len() {
            let n = ready!(Pin::new(&mut self.inner).poll_write(cx, &self.pending[self.written..]))?;
            if n == 0 {
                return Poll::Ready(Err(io::ErrorKind::WriteZero.into()));
            }
            self.written += n;
        }
        self.pending.clear();
        self.written = 0;
        Poll::Ready(Ok(()))
    }
}

/// Whether a client reads what the server writes: a write that waits for the client's window
/// for `stall` is cut, and so is a client whose reads average under `min_rate` over a
/// [`SEND_WINDOW`] in which the server had to wait. Both are timers, so a client that drains its
/// window too slowly to wake the writer is still measured.
struct SendPace {
    stall: Duration,
    min_rate: u64,
    stall_deadline: Pin<Box<Sleep>>,
    stalled: bool,
    /// Bytes sent in the window being measured (None: the client kept up so far), and its end.
    window: Option<u64>,
    window_end: Pin<Box<Sleep>>,
}

impl SendPace {
    fn new(stall: Duration, min_rate: u64) -> Self {
        Self {
            stall,
            min_rate,
            stall_deadline: Box::pin(tokio::time::sleep(stall)),
            stalled: false,
            window: None,
            window_end: Box::pin(tokio::time::sleep(SEND_WINDOW)),
        }
    }

    fn sent(&mut self, bytes: usize) {
        self.stalled = false;
        if let Some(sent) = &mut self.window {
            *sent += bytes as u64;
        }
    }

    /// A new request: the pace of the last response no longer counts.
    fn restart(&mut self) {
        self.window = None;
    }

    /// The write must wait for the client: Err when the client has stopped reading or reads too slowly.
    fn wait(&mut self, cx: &mut Context<'_>) -> io::Result<()> {
        let now = Instant::now();
        if !self.stalled {
            self.stalled = true;
            self.stall_deadline.as_mut().reset(now + self.stall);
        }
        if self.stall_deadline.as_mut().poll(cx).is_ready() {
            return Err(io::Error::new(io::ErrorKind::TimedOut, "the client stopped reading the response"));
        }
        if self.min_rate == 0 {
            return Ok(());
        }
        if self.window.is_none() {
            self.window = Some(0);
            self.window_end.as_mut().reset(now + SEND_WINDOW);
        }
        while self.window_end.as_mut().poll(cx).is_ready() {
            if self.window.unwrap_or(0) < self.min_rate.saturating_mul(SEND_WINDOW.as_secs()) {
                return Err(io::Error::new(io::ErrorKind::TimedOut, "the client reads the response too slowly"));
            }
            self.window = Some(0);
            self.window_end.as_mut().reset(Instant::now() + SEND_WINDOW);
        }
        Ok(())
    }
}

impl AsyncRead for ConnIo {
    fn poll_read(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        let this = &mut *self;
        let before = buf.filled().len();
        match Pin::new(&mut this.inner).poll_read(cx, buf) {
            Poll::Ready(Ok(())) => {
                let read = buf.filled().len() - before;
                if read > 0 {
                    this.touch(read);
                    this.send.restart();
                }
                Poll::Ready(Ok(()))
            }
            Poll::Ready(Err(e)) => Poll::Ready(Err(e)),
            Poll::Pending => {
                if this.conn.activity.load(Ordering::SeqCst) > 0 {
                    // A request is being handled: the connection is busy, not idle.
                    this.touch(0);
                } else if this.idle_deadline.as_mut().poll(cx).is_ready() {
                    return Poll::Ready(Err(io::Error::new(io::ErrorKind::TimedOut, "idle connection closed")));
                }
                Poll::Pending
            }
        }
    }
}

impl AsyncWrite for ConnIo {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<io::Result<usize>> {
        let this = &mut *self;
        ready!(this.poll_pending(cx))?;
        if let Some(replacement) = json_for_bare_error(buf) {
            this.pending = replacement;
            this.written = 0;
            // What hyper wrote is taken whole; the replacement goes out in its place.
            let _ = this.poll_pending(cx)?;
            this.touch(buf.len());
            return Poll::Ready(Ok(buf.len()));
        }
        match Pin::new(&mut this.inner).poll_write(cx, buf) {
            Poll::Ready(Ok(n)) => {
                this.touch(n);
                this.send.sent(n);
                Poll::Ready(Ok(n))
            }
            Poll::Ready(Err(e)) => Poll::Ready(Err(e)),
            Poll::Pending => {
                this.send.wait(cx)?;
                Poll::Pending
            }
        }
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        let this = &mut *self;
        ready!(this.poll_pending(cx))?;
        Pin::new(&mut this.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        let this = &mut *self;
        ready!(this.poll_pending(cx))?;
        Pin::new(&mut this.inner).poll_shutdown(cx)
    }
}

/// hyper answers a request it cannot parse itself, with an empty body and no content type (the
/// application's answers always have one). Such an answer becomes the JSON error.
fn json_for_bare_error(buf: &[u8]) -> Option<Vec<u8>> {
    if buf.len() > 1024 || !(buf.starts_with(b"HTTP/1.1 4") || buf.starts_with(b"HTTP/1.0 4")) {
        return None;
    }
    let head = std::str::from_utf8(buf).ok()?;
    if !head.ends_with("\r\n\r\n") {
        return None;
    }
    let lower = head.to_ascii_lowercase();
    if lower.contains("\r\ncontent-type:") || !lower.contains("\r\ncontent-length: 0\r\n") {
        return None;
    }
    let status: u16 = head.get(9..12)?.parse().ok()?;
    let (code, message) = match status {
        400 => ("bad_request", "the request line or a header is malformed"),
        414 => ("uri_too_long", "the request URI is too long"),
        431 => ("headers_too_large", "the request headers are too large"),
        _ => return None,
    };
    let reason = StatusCode::from_u16(status).ok()?.canonical_reason().unwrap_or("");
    let body = error_json(code, message);
    Some(
        format!(
            "HTTP/1.1 {status} {reason}\r\ncontent-type: application/json\r\ncontent-length: {}\r\nconnection: close\r\n\r\n{body}",
            body.len()
        )
        .into_bytes(),
    )
}

/// Raises the soft descriptor limit towards the hard one so that `connections` fit beside the
/// gallery's files, and returns how many connections the limit allows.
// `rlim_t` is u64 on Linux but not on every unix.
#[allow(clippy::unnecessary_cast)]
pub fn fit_descriptor_limit(connections: usize) -> usize {
    /// Descriptors kept for the gallery (catalog, segments, graphs), logs and the encode pool.
    const RESERVE: u64 = 256;
    #[cfg(unix)]
    {
        let mut limit = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
        // SAFETY: getrlimit/setrlimit only read and write the struct passed.
        if unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut limit) } != 0 {
            return connections;
        }
        let wanted = connections as u64 + RESERVE;
        if (limit.rlim_cur as u64) < wanted {
            let raised = libc::rlimit { rlim_cur: wanted.min(limit.rlim_max as u64) as libc::rlim_t, ..limit };
            if unsafe { libc::setrlimit(libc::RLIMIT_NOFILE, &raised) } == 0 {
                limit = raised;
            }
        }
        let fits = (limit.rlim_cur as u64).saturating_sub(RESERVE).max(1) as usize;
        if fits < connections {
            tracing::warn!(
                wanted = connections,
                allowed = fits,
                nofile = limit.rlim_cur as u64,
                "the descriptor limit is too low for --max-connections; lowering it"
            );
        }
        connections.min(fits)
    }
    #[cfg(not(unix))]
    connections
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hypers_empty_parse_error_answers_become_json_and_others_pass() {
        let bare = b"HTTP/1.1 431 Request Header Fields Too Large\r\ncontent-length: 0\r\ndate: Tue, 15 Dec 2026 06:00:00 GMT\r\n\r\n";
        let rewritten = String::from_utf8(json_for_bare_error(bare).unwrap()).unwrap();
        assert!(rewritten.starts_with("HTTP/1.1 431 Request Header Fields Too Large\r\n"), "{rewritten}");
        assert!(rewritten.contains("content-type: application/json"));
        assert!(
            rewritten
                .ends_with(r#"{"error":{"code":"headers_too_large","message":"the request headers are too large"}}"#)
        );
        let ours = b"HTTP/1.1 400 Bad Request\r\ncontent-type: application/json\r\ncontent-length: 0\r\n\r\n";
        assert!(json_for_bare_error(ours).is_none());
        assert!(json_for_bare_error(b"HTTP/1.1 200 OK\r\ncontent-length: 0\r\n\r\n").is_none());
        assert!(json_for_bare_error(b"HTTP/1.1 404 Not Found\r\ncontent-length: 12\r\n\r\n").is_none());
    }
}
