//! The server's own accept loop over hyper's HTTP/1 connections: the limits that `axum::serve`
//! cannot set.
//!
//! - **Header read timeout** (hyper's, with a Tokio timer): a request head must be complete within
//!   it, counted from when the connection starts waiting for that head. A client that sends its
//!   header a byte a second is cut.
//! - **Idle timeout**: a connection with no request in flight that moves no byte for this long is
//!   closed (a kept-alive connection waits at most the shorter of the two for its next request).
//! - **Body read timeout**: a request body must arrive within it of its head; past it the body
//!   reads fail, the request is answered `408 body_timeout` and the connection is closed.
//! - **Connection limit**: past it a new connection is answered `503 too_many_connections` (with
//!   `Retry-After`) and closed, so descriptors never run out (the soft `RLIMIT_NOFILE` is raised to
//!   fit the limit, or the limit lowered to fit it).
//! - **Shutdown deadline**: on SIGTERM the listener closes, idle connections close, in-flight
//!   requests get this long to finish; what is left then is dropped.
//! - hyper's own answers to a malformed request (400, 414, 431, which it sends empty) are rewritten
//!   on their way out into the JSON error every other answer uses.

use std::future::Future;
use std::io;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::task::{Context, Poll, ready};
use std::time::Duration;

use axum::Router;
use axum::body::Body;
use axum::http::{Request, StatusCode};
use http_body::{Body as HttpBody, Frame, SizeHint};
use hyper::body::Incoming;
use hyper_util::rt::{TokioIo, TokioTimer};
use tokio::io::{AsyncRead, AsyncWrite, AsyncWriteExt, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::time::{Instant, Sleep};
use tower::ServiceExt;

/// The connection-level limits (from [`super::ServeConfig`]).
#[derive(Debug, Clone, Copy)]
pub struct ConnLimits {
    pub header_read_timeout: Duration,
    pub body_read_timeout: Duration,
    pub idle_timeout: Duration,
    pub max_connections: usize,
    pub shutdown_timeout: Duration,
}

/// Largest request head hyper buffers (beyond it: 431); also bounds each connection's read buffer.
pub const MAX_HEAD_BYTES: usize = 128 << 10;
/// Refused connections being answered at once; beyond it a refused connection is just closed.
const MAX_REFUSING: usize = 64;

/// Set on a request whose body did not arrive within the body read timeout.
#[derive(Clone, Default)]
pub struct BodyTimedOut(pub Arc<AtomicBool>);

impl BodyTimedOut {
    pub fn get(&self) -> bool {
        self.0.load(Ordering::SeqCst)
    }
}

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
        let Some(slot) = Slot::take(&open, limits.max_connections) else {
            refuse(stream, &refusing);
            continue;
        };
        let activity = Arc::new(AtomicUsize::new(0));
        let io = TokioIo::new(ConnIo::new(stream, Arc::clone(&activity), limits.idle_timeout));
        let app = app.clone();
        let body_timeout = limits.body_read_timeout;
        let service = hyper::service::service_fn(move |request: Request<Incoming>| {
            let in_flight = InFlight::begin(&activity);
            let flag = BodyTimedOut::default();
            let (mut parts, body) = request.into_parts();
            parts.extensions.insert(flag.clone());
            // The peer, for per-client rate limiting.
            parts.extensions.insert(axum::extract::ConnectInfo(peer));
            let body = Body::new(TimedBody::new(body, body_timeout, flag));
            let response = app.clone().oneshot(Request::from_parts(parts, body));
            async move {
                let response = response.await;
                drop(in_flight);
                response
            }
        });
        let connection = graceful.watch(http.serve_connection(io, service));
        tokio::spawn(async move {
            if let Err(e) = connection.await {
                tracing::debug!(error = %e, "connection ended with an error");
            }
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
}

impl Drop for Slot {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

/// A request being handled on a connection (the connection is not idle while one is).
struct InFlight(Arc<AtomicUsize>);

impl InFlight {
    fn begin(activity: &Arc<AtomicUsize>) -> Self {
        activity.fetch_add(1, Ordering::SeqCst);
        Self(Arc::clone(activity))
    }
}

impl Drop for InFlight {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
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
    /// Requests in flight on this connection.
    activity: Arc<AtomicUsize>,
    idle: Duration,
    idle_deadline: Pin<Box<Sleep>>,
    /// A rewritten answer still to be written (and how much of it is written).
    pending: Vec<u8>,
    written: usize,
}

impl ConnIo {
    fn new(inner: TcpStream, activity: Arc<AtomicUsize>, idle: Duration) -> Self {
        Self {
            inner,
            activity,
            idle,
            idle_deadline: Box::pin(tokio::time::sleep(idle)),
            pending: Vec::new(),
            written: 0,
        }
    }

    fn touch(&mut self) {
        self.idle_deadline.as_mut().reset(Instant::now() + self.idle);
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

impl AsyncRead for ConnIo {
    fn poll_read(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        let this = &mut *self;
        let before = buf.filled().len();
        match Pin::new(&mut this.inner).poll_read(cx, buf) {
            Poll::Ready(Ok(())) => {
                if buf.filled().len() > before {
                    this.touch();
                }
                Poll::Ready(Ok(()))
            }
            Poll::Ready(Err(e)) => Poll::Ready(Err(e)),
            Poll::Pending => {
                if this.activity.load(Ordering::SeqCst) > 0 {
                    // A request is being handled: the connection is busy, not idle.
                    this.touch();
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
            this.touch();
            return Poll::Ready(Ok(buf.len()));
        }
        let n = ready!(Pin::new(&mut this.inner).poll_write(cx, buf))?;
        this.touch();
        Poll::Ready(Ok(n))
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

/// A request body that fails once its deadline has passed (and says so through [`BodyTimedOut`]).
struct TimedBody {
    inner: Incoming,
    deadline: Pin<Box<Sleep>>,
    flag: BodyTimedOut,
}

impl TimedBody {
    fn new(inner: Incoming, timeout: Duration, flag: BodyTimedOut) -> Self {
        Self { inner, deadline: Box::pin(tokio::time::sleep(timeout)), flag }
    }
}

#[derive(Debug, thiserror::Error)]
#[error("the request body did not arrive within the body read timeout")]
pub struct BodyTimeout;

impl HttpBody for TimedBody {
    type Data = hyper::body::Bytes;
    type Error = Box<dyn std::error::Error + Send + Sync>;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Self::Data>, Self::Error>>> {
        let this = &mut *self;
        if this.flag.get() {
            return Poll::Ready(Some(Err(Box::new(BodyTimeout))));
        }
        if let Poll::Ready(frame) = Pin::new(&mut this.inner).poll_frame(cx) {
            return Poll::Ready(frame.map(|f| f.map_err(Into::into)));
        }
        if this.deadline.as_mut().poll(cx).is_ready() {
            this.flag.0.store(true, Ordering::SeqCst);
            return Poll::Ready(Some(Err(Box::new(BodyTimeout))));
        }
        Poll::Pending
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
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
