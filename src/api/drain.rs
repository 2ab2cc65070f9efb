//! Early answers that reach the client: what a handler leaves of a request body is read and
//! dropped (a bounded amount) before the answer goes out.
//!
//! Why: a handler that refuses an upload early (401, 413, 415, 503) stops reading it. If the server
//! then closes with unread bytes in its receive buffer, the kernel resets the connection, and a
//! client still sending gets a broken pipe instead of the JSON error it should have read.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use axum::body::{Body, BodyDataStream};
use axum::extract::Request;
use axum::http::header;
use futures_util::StreamExt;
use tokio::sync::Mutex;

/// Unread request bytes beyond this are not drained: the connection closes instead.
pub const MAX_DRAIN_BYTES: u64 = 16 << 20;
/// A client that sends slower than this is not waited for.
pub const MAX_DRAIN_TIME: Duration = Duration::from_secs(5);
/// A client that sends nothing for this long is not sending its body (it waits for the answer, or
/// holds the body back on purpose): the answer goes without more waiting.
pub const MAX_DRAIN_GAP: Duration = Duration::from_secs(1);

/// The part of a request body its handler did not read.
pub struct Leftover {
    rest: Arc<Mutex<BodyDataStream>>,
    declared: Option<u64>,
    /// The client waits for `100 Continue` before it sends the body.
    expects_continue: bool,
    /// The handler asked for the body (which makes hyper send `100 Continue`).
    polled: Arc<AtomicBool>,
}

/// Hands the handler a body that reads through a shared stream, and keeps that stream, so what the
/// handler leaves can be drained after it has answered.
pub fn tap(request: Request) -> (Request, Leftover) {
    let declared =
        request.headers().get(header::CONTENT_LENGTH).and_then(|v| v.to_str().ok()).and_then(|v| v.parse::<u64>().ok());
    let expects_continue = request
        .headers()
        .get(header::EXPECT)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.eq_ignore_ascii_case("100-continue"));
    let (parts, body) = request.into_parts();
    let rest = Arc::new(Mutex::new(body.into_data_stream()));
    let polled = Arc::new(AtomicBool::new(false));
    let reader = futures_util::stream::unfold((Arc::clone(&rest), Arc::clone(&polled)), |(rest, polled)| async move {
        polled.store(true, Ordering::SeqCst);
        let next = rest.lock().await.next().await;
        next.map(|chunk| (chunk, (rest, polled)))
    });
    (Request::from_parts(parts, Body::from_stream(reader)), Leftover { rest, declared, expects_continue, polled })
}

impl Leftover {
    /// Reads and drops the unread rest, up to [`MAX_DRAIN_BYTES`] and [`MAX_DRAIN_TIME`]. A body
    /// declared larger than that is left alone: reading part of it would not save the connection.
    /// A client that waits for `100 Continue` which it was never sent, or that pauses for
    /// [`MAX_DRAIN_GAP`], is not waited for. Returns the bytes drained.
    pub async fn drain(self) -> u64 {
        if self.declared.is_some_and(|n| n > MAX_DRAIN_BYTES) {
            return 0;
        }
        if self.expects_continue && !self.polled.load(Ordering::SeqCst) {
            // It sends no body until told to; the answer tells it not to.
            return 0;
        }
        let mut drained = 0u64;
        let _ = tokio::time::timeout(MAX_DRAIN_TIME, async {
            let mut rest = self.rest.lock().await;
            while let Ok(Some(Ok(chunk))) = tokio::time::timeout(MAX_DRAIN_GAP, rest.next()).await {
                drained += chunk.len() as u64;
                if drained > MAX_DRAIN_BYTES {
                    break;
                }
            }
        })
        .await;
        drained
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sized(body: &'static [u8]) -> Request {
        Request::builder().header(header::CONTENT_LENGTH, body.len()).body(Body::from(body)).unwrap()
    }

    #[tokio::test]
    async fn what_the_handler_left_is_drained_and_what_it_read_is_not_counted() {
        let (request, leftover) = tap(sized(b"0123456789"));
        let mut stream = request.into_body().into_data_stream();
        let first = stream.next().await.unwrap().unwrap();
        assert_eq!(&first[..], b"0123456789");
        drop(stream);
        assert_eq!(leftover.drain().await, 0, "the handler read it all");

        let (request, leftover) = tap(sized(b"unread body"));
        drop(request);
        assert_eq!(leftover.drain().await, 11);
    }

    #[tokio::test]
    async fn a_client_that_waits_for_100_continue_or_stops_sending_is_not_waited_for() {
        let request = Request::builder()
            .header(header::EXPECT, "100-continue")
            .header(header::CONTENT_LENGTH, 10)
            .body(Body::from(&b"0123456789"[..]))
            .unwrap();
        let (_request, leftover) = tap(request);
        assert_eq!(leftover.drain().await, 0, "never asked for the body");

        // A body that sends 3 bytes and then nothing: drained until the gap, not MAX_DRAIN_TIME.
        let stalled =
            futures_util::stream::once(async { Ok::<_, std::io::Error>(axum::body::Bytes::from_static(b"abc")) })
                .chain(futures_util::stream::pending());
        let (_request, leftover) = tap(Request::builder().body(Body::from_stream(stalled)).unwrap());
        let start = std::time::Instant::now();
        assert_eq!(leftover.drain().await, 3);
        assert!(start.elapsed() < MAX_DRAIN_GAP + Duration::from_millis(500), "{:?}", start.elapsed());
    }

    #[tokio::test]
    async fn a_body_declared_too_large_is_not_drained() {
        let request = Request::builder()
            .header(header::CONTENT_LENGTH, (MAX_DRAIN_BYTES + 1).to_string())
            .body(Body::from(&b"abc"[..]))
            .unwrap();
        let (_request, leftover) = tap(request);
        assert_eq!(leftover.drain().await, 0);
    }
}
