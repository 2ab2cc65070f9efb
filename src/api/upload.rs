//! Reading an uploaded image: `multipart/form-data` with an `image` part (plus text fields), or a
//! raw `image/jpeg` / `image/png` / `image/webp` body (fields then come from the query string).
//!
//! Every rejection is an [`ApiError`]: 413 past the byte limit, 415 for other content types and
//! for HEIC/HEIF (declared or sniffed: the answer says how to convert it), 400 for a malformed form.
//! A file part under another name than `image` (one with a filename, an image content type or an
//! image's magic bytes) is never read as a text field: without an `image` part the answer is
//! `missing_image`, naming the part that was sent. Decoding happens later, on the encode pool.

use std::collections::HashMap;

use axum::body::Bytes;
use axum::extract::multipart::MultipartError;
use axum::extract::{FromRequest, Multipart, Request};
use axum::http::{StatusCode, header};

use super::error::{ApiError, ApiResult, clip};
use super::part_headers;
use crate::image_kind::{HEIF_UNSUPPORTED, ImageKind};

/// Parts a form may have: an image and a handful of fields. Thousands of tiny parts are refused
/// rather than parsed one by one into the field map.
pub const MAX_PARTS: usize = 64;

pub struct UploadedImage {
    pub bytes: Bytes,
    /// `jpg`, `png` or `webp`, from the magic bytes or else the declared type.
    pub extension: &'static str,
    /// Text fields of the form, or the query string's parameters.
    pub fields: HashMap<String, String>,
}

impl UploadedImage {
    pub fn field<T: std::str::FromStr>(&self, name: &'static str) -> ApiResult<Option<T>> {
        match self.fields.get(name).map(|s| s.trim()).filter(|s| !s.is_empty()) {
            None => Ok(None),
            Some(text) => text.parse().map(Some).map_err(|_| {
                ApiError::bad_request("invalid_field", format!("field {name}: cannot parse {:?}", clip(text)))
            }),
        }
    }
}

/// Reads the request body, at most `limit` bytes of it. `query` holds the query string's fields.
pub async fn read_upload(request: Request, limit: usize, query: HashMap<String, String>) -> ApiResult<UploadedImage> {
    let content_type =
        request.headers().get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).unwrap_or("").to_ascii_lowercase();
    let media_type = content_type.split(';').next().unwrap_or("").trim().to_string();
    match media_type.as_str() {
        "multipart/form-data" => read_multipart(request, limit, query).await,
        declared => match ImageKind::from_media_type(declared) {
            Some(kind) if !kind.decodable() => Err(undecodable()),
            Some(kind) => {
                let bytes =
                    axum::body::to_bytes(request.into_body(), limit).await.map_err(|e| body_error(&e, limit))?;
                let extension = stored_extension(&bytes, Some(kind))?;
                Ok(UploadedImage { bytes, extension, fields: query })
            }
            None if declared.is_empty() => Err(ApiError::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported_media_type",
                "send multipart/form-data with an `image` part, or an image/jpeg, image/png or image/webp body",
            )),
            None => Err(ApiError::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported_media_type",
                format!(
                    "content type {} is not accepted; use multipart/form-data, image/jpeg, image/png or \
                     image/webp",
                    clip(declared)
                ),
            )),
        },
    }
}

/// The 415 for an image panoloc recognises but cannot decode (HEIC), saying how to convert it.
fn undecodable() -> ApiError {
    ApiError::new(StatusCode::UNSUPPORTED_MEDIA_TYPE, "unsupported_media_type", HEIF_UNSUPPORTED)
}

/// The extension an upload is stored under: its magic bytes decide, else its declared type, else
/// `jpg` (the decoder refuses what is not an image later, with its own reason). HEIC is refused here.
fn stored_extension(bytes: &[u8], declared: Option<ImageKind>) -> ApiResult<&'static str> {
    match ImageKind::sniff(bytes).or(declared) {
        Some(kind) if !kind.decodable() => Err(undecodable()),
        Some(kind) => Ok(kind.extension()),
        None => Ok(ImageKind::Jpeg.extension()),
    }
}

async fn read_multipart(
    request: Request,
    limit: usize,
    mut fields: HashMap<String, String>,
) -> ApiResult<UploadedImage> {
    let request = match request.headers().get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()) {
        Some(content_type) => match multer::parse_boundary(content_type) {
            Ok(boundary) => request
                .map(|body| axum::body::Body::from_stream(part_headers::bounded(body.into_data_stream(), &boundary))),
            // Multipart::from_request refuses it below.
            Err(_) => request,
        },
        None => request,
    };
    let mut form = Multipart::from_request(request, &())
        .await
        .map_err(|e| ApiError::bad_request("invalid_multipart", clip(&e.body_text())))?;
    let mut image = None;
    // The first file part under another name (`photo`, `file`...), for the error if `image` is missing.
    let mut stray_file: Option<String> = None;
    let mut total = 0usize;
    let mut parts = 0usize;
    loop {
        let field = match form.next_field().await {
            Ok(Some(field)) => field,
            Ok(None) => break,
            Err(e) => return Err(multipart_error(&e, limit)),
        };
        parts += 1;
        if parts > MAX_PARTS {
            return Err(ApiError::bad_request(
                "invalid_multipart",
                format!("the form has more than {MAX_PARTS} parts"),
            ));
        }
        let name = field.name().unwrap_or("").to_string();
        let declared = field.content_type().map(str::to_ascii_lowercase);
        let has_filename = field.file_name().is_some();
        let data = field.bytes().await.map_err(|e| multipart_error(&e, limit))?;
        total += data.len();
        if total > limit {
            return Err(too_large(limit));
        }
        if name == "image" {
            if image.is_some() {
                return Err(ApiError::bad_request("invalid_multipart", "more than one `image` part"));
            }
            image = Some((data, declared));
        } else if !name.is_empty() && is_file(has_filename, declared.as_deref(), &data) {
            // A photo sent under another name: not a text field, and named in the error below.
            stray_file.get_or_insert(name);
        } else if !name.is_empty() {
            let text = String::from_utf8(data.to_vec()).map_err(|_| {
                ApiError::bad_request("invalid_field", format!("field {} is not UTF-8 text", clip(&name)))
            })?;
            fields.insert(name, text);
        }
    }
    let (bytes, declared) = image.ok_or_else(|| match &stray_file {
        Some(name) => ApiError::bad_request(
            "missing_image",
            format!("expected a file field named `image` (got `{}`)", clip(name)),
        ),
        None => ApiError::bad_request("missing_image", "no `image` part in the form"),
    })?;
    let extension = stored_extension(&bytes, declared.as_deref().and_then(ImageKind::from_media_type))?;
    Ok(UploadedImage { bytes, extension, fields })
}

/// Whether a form part is a file rather than a text field: it has a filename, declares an image
/// (or opaque binary) content type, or starts with an image's magic bytes.
fn is_file(has_filename: bool, declared: Option<&str>, data: &[u8]) -> bool {
    has_filename
        || declared.is_some_and(|t| t.starts_with("image/") || t == "application/octet-stream")
        || ImageKind::sniff(data).is_some()
}

fn too_large(limit: usize) -> ApiError {
    ApiError::new(StatusCode::PAYLOAD_TOO_LARGE, "payload_too_large", format!("the body is larger than {limit} bytes"))
}

fn body_error(err: &axum::Error, limit: usize) -> ApiError {
    let text = err.to_string();
    if text.contains("length limit") {
        too_large(limit)
    } else {
        ApiError::bad_request("invalid_body", format!("reading the body: {text}"))
    }
}

fn multipart_error(err: &MultipartError, limit: usize) -> ApiError {
    if err.status() == StatusCode::PAYLOAD_TOO_LARGE {
        return too_large(limit);
    }
    if let Some(bound) = cause::<part_headers::PartHeadersTooLong>(err) {
        return ApiError::bad_request("invalid_multipart", bound.to_string());
    }
    // multer's messages name the field, whose name is the client's.
    ApiError::bad_request("invalid_multipart", clip(&err.body_text()))
}

/// The first error of type `E` among `err` and its sources.
fn cause<'a, E: std::error::Error + 'static>(err: &'a (dyn std::error::Error + 'static)) -> Option<&'a E> {
    std::iter::successors(Some(err), |e| e.source()).find_map(|e| e.downcast_ref::<E>())
}
