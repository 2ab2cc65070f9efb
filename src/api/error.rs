//! The one error type of the HTTP API: every failure becomes `{"error":{"code","message"}}` with
//! a proper status, so a client never has to parse plain text or guess from a status alone.

use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Serialize;

#[derive(Debug)]
pub struct ApiError {
    pub status: StatusCode,
    /// Stable, machine-readable: clients branch on it.
    pub code: &'static str,
    /// For people; may change.
    pub message: String,
    /// Seconds, for 503, 507 and 429.
    pub retry_after: Option<u64>,
}

#[derive(Serialize)]
struct Body<'a> {
    error: Inner<'a>,
}

#[derive(Serialize)]
struct Inner<'a> {
    code: &'a str,
    message: &'a str,
}

impl ApiError {
    pub fn new(status: StatusCode, code: &'static str, message: impl Into<String>) -> Self {
        Self { status, code, message: message.into(), retry_after: None }
    }

    pub fn bad_request(code: &'static str, message: impl Into<String>) -> Self {
        Self::new(StatusCode::BAD_REQUEST, code, message)
    }

    pub fn not_found(message: impl Into<String>) -> Self {
        Self::new(StatusCode::NOT_FOUND, "not_found", message)
    }

    pub fn busy(message: impl Into<String>, retry_after: u64) -> Self {
        Self { retry_after: Some(retry_after), ..Self::new(StatusCode::SERVICE_UNAVAILABLE, "overloaded", message) }
    }

    /// The disk is full: nothing was stored, and the same request may succeed later.
    pub fn insufficient_storage(retry_after: u64) -> Self {
        Self {
            retry_after: Some(retry_after),
            ..Self::new(
                StatusCode::INSUFFICIENT_STORAGE,
                "insufficient_storage",
                "the server's disk is full; nothing was stored, retry later",
            )
        }
    }

    /// The store (a database) is out of reach: the client may retry shortly.
    pub fn store_unavailable(err: &anyhow::Error) -> Self {
        tracing::warn!(error = %format!("{err:#}"), "the gallery store is unavailable");
        Self::store_unreachable()
    }

    /// [`ApiError::store_unavailable`] without a log line, for a cause logged once elsewhere (a
    /// node that started while its database was down logs each attempt to reach it, not each request).
    pub fn store_unreachable() -> Self {
        Self {
            retry_after: Some(STORE_UNAVAILABLE_RETRY_S),
            ..Self::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "store_unavailable",
                "the gallery's database cannot be reached; retry shortly",
            )
        }
    }

    /// Logs the cause and tells the client only that it was our fault.
    pub fn internal(err: &anyhow::Error) -> Self {
        tracing::error!(error = %format!("{err:#}"), "internal error");
        Self::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", "internal error; see the server log")
    }
}

impl From<anyhow::Error> for ApiError {
    fn from(err: anyhow::Error) -> Self {
        if crate::gallery::is_disk_full(&err) {
            tracing::warn!(error = %format!("{err:#}"), "disk full");
            return Self::insufficient_storage(DISK_FULL_RETRY_S);
        }
        if crate::pgstore::is_unavailable(&err) {
            return Self::store_unavailable(&err);
        }
        Self::internal(&err)
    }
}

/// What a client is told to wait while the database is out of reach: a restart or failover takes seconds.
const STORE_UNAVAILABLE_RETRY_S: u64 = 2;

/// What a client is told to wait after a full disk: space usually comes back by an operator's hand.
const DISK_FULL_RETRY_S: u64 = 30;

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = Body { error: Inner { code: self.code, message: &self.message } };
        let mut response = (self.status, axum::Json(body)).into_response();
        if self.status == StatusCode::UNAUTHORIZED {
            response
                .headers_mut()
                .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static(r#"Bearer realm="panoloc""#));
        }
        if let Some(seconds) = self.retry_after {
            response.headers_mut().insert(header::RETRY_AFTER, HeaderValue::from(seconds));
        }
        response
    }
}

/// Most characters of a client's text an error message quotes.
pub const MAX_QUOTED_CHARS: usize = 64;

/// A client's text as an error message quotes it: its first [`MAX_QUOTED_CHARS`] characters, so a
/// megabyte field, name or id is not echoed back whole.
pub fn clip(text: &str) -> String {
    match text.char_indices().nth(MAX_QUOTED_CHARS) {
        Some((end, _)) => format!("{}...", &text[..end]),
        None => text.to_string(),
    }
}

/// The code of an error answer that only has a status (made by axum, tower-http or hyper).
pub fn code_for_status(status: StatusCode) -> &'static str {
    match status.as_u16() {
        400 => "bad_request",
        401 => "unauthorized",
        403 => "forbidden",
        404 => "not_found",
        405 => "method_not_allowed",
        408 => "request_timeout",
        413 => "payload_too_large",
        414 => "uri_too_long",
        415 => "unsupported_media_type",
        422 => "unprocessable",
        429 => "too_many_requests",
        431 => "headers_too_large",
        503 => "unavailable",
        500..=599 => "internal",
        _ => "error",
    }
}

pub type ApiResult<T> = Result<T, ApiError>;
