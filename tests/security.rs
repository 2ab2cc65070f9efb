//! Security (issues 17 and 33): per-client rate limiting of `/v1/localize` (429 `rate_limited` with
//! Retry-After, off by default), CORS off unless origins are configured, the admin token never in
//! the server's log, even at trace, taken from a file, and its `Bearer` scheme in any case.

mod common;

use std::process::Stdio;

use common::server::{ADMIN_TOKEN, Server, base_gallery_copy, multipart};
use serde_json::Value;

/// A raw localize body that passes the limiter and fails at once (not an image): cheap to send.
fn bad_photo(server: &Server) -> (u16, ureq::http::HeaderMap, Value) {
    let (status, headers, body) = server.request("POST", "/v1/localize", Some("image/jpeg"), None, b"not a photo");
    (status, headers, serde_json::from_slice(&body).unwrap())
}

#[test]
fn a_client_past_its_rate_gets_429_with_retry_after_and_the_limit_is_off_by_default() {
    let (_dir, gallery) = base_gallery_copy();
    let server = Server::start(&gallery, &["--rate-limit-per-minute", "6", "--rate-limit-burst", "2"], None);
    for _ in 0..2 {
        let (status, _, body) = bad_photo(&server);
        assert_eq!((status, body["error"]["code"].as_str()), (400, Some("invalid_image")), "{body}");
    }
    let (status, headers, body) = bad_photo(&server);
    assert_eq!((status, body["error"]["code"].as_str()), (429, Some("rate_limited")), "{body}");
    let retry: u64 = headers["retry-after"].to_str().unwrap().parse().unwrap();
    // 6 a minute: the next request is allowed within 10 s.
    assert!((1..=10).contains(&retry), "Retry-After {retry}");
    assert!(headers["content-type"].to_str().unwrap().starts_with("application/json"));
    // Other routes are not limited.
    assert_eq!(server.json("/healthz").0, 200);
    drop(server);

    let (_dir, gallery) = base_gallery_copy();
    let server = Server::start(&gallery, &[], None);
    for i in 0..30 {
        let (status, _, body) = bad_photo(&server);
        assert_eq!(status, 400, "request {i}: {body}");
    }
}

/// `GET path` with an `Origin` header (and more headers), through a raw request.
fn with_origin(server: &Server, method: &str, path: &str, headers: &[(&str, &str)]) -> (u16, ureq::http::HeaderMap) {
    let mut builder = ureq::http::Request::builder().method(method).uri(server.url(path));
    for (name, value) in headers {
        builder = builder.header(*name, *value);
    }
    let response = server.agent.run(builder.body(Vec::new()).unwrap()).unwrap();
    (response.status().as_u16(), response.headers().clone())
}

#[test]
fn cors_is_off_unless_origins_are_configured() {
    let (_dir, gallery) = base_gallery_copy();
    let server = Server::start(&gallery, &[], None);
    let (status, headers) = with_origin(&server, "GET", "/v1/panoramas", &[("origin", "https://evil.example")]);
    assert_eq!(status, 200);
    assert!(!headers.contains_key("access-control-allow-origin"), "{headers:?}");
    let preflight = [("origin", "https://evil.example"), ("access-control-request-method", "POST")];
    let (status, headers) = with_origin(&server, "OPTIONS", "/v1/localize", &preflight);
    assert_eq!(status, 405);
    assert!(!headers.contains_key("access-control-allow-origin"), "{headers:?}");
    drop(server);

    let (_dir, gallery) = base_gallery_copy();
    let server = Server::start(&gallery, &["--cors-origin", "https://app.example"], None);
    let (_, headers) = with_origin(&server, "GET", "/v1/panoramas", &[("origin", "https://app.example")]);
    assert_eq!(headers.get("access-control-allow-origin").map(|v| v.to_str().unwrap()), Some("https://app.example"));
    let (_, headers) = with_origin(&server, "GET", "/v1/panoramas", &[("origin", "https://evil.example")]);
    assert!(!headers.contains_key("access-control-allow-origin"), "{headers:?}");
    let preflight = [("origin", "https://app.example"), ("access-control-request-method", "POST")];
    let (status, headers) = with_origin(&server, "OPTIONS", "/v1/localize", &preflight);
    assert_eq!(status, 200);
    assert_eq!(headers.get("access-control-allow-origin").map(|v| v.to_str().unwrap()), Some("https://app.example"));
    // Admin calls stay same-origin: no Authorization header is allowed cross-origin.
    let allowed = headers.get("access-control-allow-headers").map(|v| v.to_str().unwrap().to_ascii_lowercase());
    assert!(!allowed.unwrap_or_default().contains("authorization"));
}

#[test]
fn the_admin_token_never_appears_in_the_log_even_at_trace() {
    let (dir, gallery) = base_gallery_copy();
    let log_path = dir.path().join("serve.log");
    let log = std::fs::File::create(&log_path).unwrap();
    let wrong = "wrong-token-that-is-also-secret-4242";
    // PANOLOC_LOG is the filter the binary reads (RUST_LOG is not): every target at trace.
    let server =
        Server::start_with_stderr(&gallery, &[], Some(ADMIN_TOKEN), &[("PANOLOC_LOG", "trace")], Stdio::from(log));
    // The token on every admin route, right and wrong, with a body the server refuses after reading.
    let tiny = {
        let mut out = Vec::new();
        image::RgbImage::from_pixel(8, 4, image::Rgb([1, 2, 3]))
            .write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Jpeg)
            .unwrap();
        out
    };
    let (ct, body) = multipart(&[("lat", "1"), ("lon", "2")], Some((&tiny, "image/jpeg")));
    for token in [ADMIN_TOKEN, wrong] {
        let (status, _, _) = server.request("POST", "/v1/admin/panoramas", Some(&ct), Some(token), &body);
        assert!(status == 400 || status == 401, "{status}");
        let (status, _, _) = server.request("GET", "/v1/admin/jobs/999", None, Some(token), b"");
        assert!(status == 404 || status == 401, "{status}");
        let (status, _, _) = server.request("DELETE", "/v1/admin/panoramas/999", None, Some(token), b"");
        assert!(status == 404 || status == 401, "{status}");
    }
    assert_eq!(server.terminate().code(), Some(0));
    let text = std::fs::read_to_string(&log_path).unwrap();
    assert!(text.contains("request") && text.contains("/v1/admin/panoramas"), "the log was not captured: {text}");
    // Trace for real: the token check's own trace line, once for each of the 6 admin requests.
    let checks = text.lines().filter(|l| l.contains("TRACE") && l.contains("admin bearer token checked")).count();
    assert!(checks >= 6, "{checks} trace lines of the token check in the log: {text}");
    assert!(text.contains("DEBUG"), "no debug lines in the log: {text}");
    assert!(!text.contains(ADMIN_TOKEN), "the admin token is in the log");
    assert!(!text.contains(wrong), "a presented token is in the log");
}

/// `GET /v1/admin/jobs/999` with an `Authorization` header as given: the status (404 once authorized).
fn job_status(server: &Server, authorization: &str) -> u16 {
    let request = ureq::http::Request::builder()
        .uri(server.url("/v1/admin/jobs/999"))
        .header("authorization", authorization)
        .body(Vec::new())
        .unwrap();
    server.agent.run(request).unwrap().status().as_u16()
}

#[test]
fn the_admin_token_comes_from_a_file_its_scheme_in_any_case_and_the_flag_is_warned_of() {
    let (dir, gallery) = base_gallery_copy();
    let token_file = dir.path().join("admin_token");
    std::fs::write(&token_file, format!("{ADMIN_TOKEN}\n")).unwrap();
    let log_path = dir.path().join("serve.log");
    let file_flag = ["--admin-token-file", token_file.to_str().unwrap()];
    let server = Server::start_with_stderr(
        &gallery,
        &file_flag,
        None,
        &[],
        Stdio::from(std::fs::File::create(&log_path).unwrap()),
    );
    // RFC 6750 after RFC 9110: the scheme is case-insensitive; the trailing newline is not the token's.
    for scheme in ["Bearer", "bearer", "BEARER", "bEaReR"] {
        assert_eq!(job_status(&server, &format!("{scheme} {ADMIN_TOKEN}")), 404, "{scheme}");
    }
    assert_eq!(job_status(&server, &format!("Bearer  {ADMIN_TOKEN}")), 404, "two spaces");
    for wrong in [
        format!("Bearer {ADMIN_TOKEN}x"),
        format!("Basic {ADMIN_TOKEN}"),
        format!("Bearer{ADMIN_TOKEN}"),
        ADMIN_TOKEN.into(),
    ] {
        assert_eq!(job_status(&server, &wrong), 401, "{wrong}");
    }
    assert_eq!(server.terminate().code(), Some(0));
    let log = std::fs::read_to_string(&log_path).unwrap();
    assert!(!log.contains("process list"), "a token from a file is not warned of: {log}");

    // From the environment: no warning. On the command line: a warning at start.
    for (flags, env_token, warned) in
        [(vec![], Some(ADMIN_TOKEN), false), (vec!["--admin-token", ADMIN_TOKEN], None, true)]
    {
        let log_path = dir.path().join("serve-flag.log");
        let log = Stdio::from(std::fs::File::create(&log_path).unwrap());
        let server = Server::start_with_stderr(&gallery, &flags, env_token, &[], log);
        assert_eq!(job_status(&server, &format!("Bearer {ADMIN_TOKEN}")), 404);
        assert_eq!(server.terminate().code(), Some(0));
        let log = std::fs::read_to_string(&log_path).unwrap();
        assert_eq!(log.contains("WARN") && log.contains("process list"), warned, "flags {flags:?}: {log}");
        assert!(!log.contains(ADMIN_TOKEN), "the token is in the log");
    }

    // A file and a token at once, or an empty file: the server refuses to start, saying why.
    let both = common::server::panoloc()
        .args(["serve", "--addr", "127.0.0.1:0", "--gallery"])
        .arg(&gallery)
        .args(file_flag)
        .env("PANOLOC_ADMIN_TOKEN", ADMIN_TOKEN)
        .output()
        .unwrap();
    assert!(!both.status.success());
    assert!(String::from_utf8_lossy(&both.stderr).contains("give the admin token once"), "{both:?}");
    std::fs::write(&token_file, "\n").unwrap();
    let empty = common::server::panoloc()
        .args(["serve", "--addr", "127.0.0.1:0", "--gallery"])
        .arg(&gallery)
        .args(file_flag)
        .env_remove("PANOLOC_ADMIN_TOKEN")
        .output()
        .unwrap();
    assert!(!empty.status.success());
    assert!(String::from_utf8_lossy(&empty.stderr).contains("is empty"), "{empty:?}");
}
