//! Early answers that reach the client: what a handler leaves of a request body is read and
//! dropped (a bounded amount) before the answer goes out.
//!
//! Why: a handler that refuses an upload early (401, 413, 415, 503) stops reading it. If the server
//! then closes with unread bytes in its receive buffer, the kernel resets the connection, and a
//! client still sending gets a broken pipe instead of the JSON error it should have read.

use std::sync::Arc;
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

/// The part of a request body its handler did not read.
pub struct Leftover {
    rest: Arc<Mutex<BodyDataStream>>,
    declared: Option<u64>,
}

/// Hands the handler a body that reads through a shared stream, and keeps that stream, so what the
/// handler leaves can be drained after it has answered.
pub fn tap(request: Request) -> (Request, Leftover) {
    let declared =
        request.headers().get(header::CONTENT_LENGTH).and_then(|v| v.to_str().ok()).and_then(|v| v.parse::<u64>().ok());
    let (parts, body) = request.into_parts();
    let rest = Arc::new(Mutex::new(body.into_data_stream()));
    let reader = futures_util::stream::unfold(Arc::clone(&rest), |rest| async move {
        let next = rest.lock().await.next().await;
        next.map(|chunk| (chunk, rest))
    });
    (Request::from_parts(parts, Body::from_stream(reader)), Leftover { rest, declared })
}

impl Leftover {
    /// Reads and drops the unread rest, up to [`MAX_DRAIN_BYTES`] and [`MAX_DRAIN_TIME`]. A body
    /// declared larger than that is left alone: reading part of it would not save the connection.
    /// Returns the bytes drained.
    pub async fn drain(self) -> u64 {
        if self.declared.is_some_and(|n| n > MAX_DRAIN_BYTES) {
            return 0;
        }
        let mut drained = 0u64;
        let _ = tokio::time::timeout(MAX_DRAIN_TIME, async {
            let mut rest = self.rest.lock().await;
            while let Some(Ok(chunk)) = rest.next().await {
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
    async fn a_body_declared_too_large_is_not_drained() {
        let request = Request::builder()
            .header(header::CONTENT_LENGTH, (MAX_DRAIN_BYTES + 1).to_string())
            .body(Body::from(&b"abc"[..]))
            .unwrap();
        let (_request, leftover) = tap(request);
        assert_eq!(leftover.drain().await, 0);
    }
}
