//! The HTTP layer under misbehaving clients (issue 17): slow and idle connections are cut, the
//! connection count is bounded, bodies are refused before they are read, SIGTERM is not held by a
//! half-sent request, and every answer the HTTP layer makes itself is the JSON error. Each test
//! starts the real `panoloc serve` on loopback and speaks raw HTTP/1.1 over TCP.

mod common;

use std::io::{ErrorKind, Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

use common::server::{ADMIN_TOKEN, Server, base_gallery_copy};
use serde_json::Value;

fn addr(server: &Server) -> String {
    server.base.strip_prefix("http://").unwrap().to_string()
}

fn connect(server: &Server) -> TcpStream {
    let stream = TcpStream::connect(addr(server)).unwrap();
    stream.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    stream
}

/// An answer read off a raw connection.
struct Answer {
    status: u16,
    head: String,
    body: Value,
}

impl Answer {
    fn header(&self, name: &str) -> Option<String> {
        self.head.lines().find_map(|line| {
            let (n, v) = line.split_once(':')?;
            n.trim().eq_ignore_ascii_case(name).then(|| v.trim().to_string())
        })
    }

    fn code(&self) -> &str {
        self.body["error"]["code"].as_str().unwrap_or_else(|| panic!("not a JSON error: {} {}", self.head, self.body))
    }
}

/// Reads one answer (head and a content-length body) from `stream`.
fn read_answer(stream: &mut TcpStream) -> Answer {
    let mut buf = Vec::new();
    let mut chunk = [0u8; 8192];
    let head_end = loop {
        if let Some(i) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            break i + 4;
        }
        let n = stream.read(&mut chunk).unwrap_or_else(|e| panic!("reading an answer: {e} (got {buf:?})"));
        assert!(n > 0, "closed before an answer: {:?}", String::from_utf8_lossy(&buf));
        buf.extend_from_slice(&chunk[..n]);
    };
    let head = String::from_utf8_lossy(&buf[..head_end]).to_string();
    let status: u16 = head[9..12].parse().unwrap();
    let mut answer = Answer { status, head, body: Value::Null };
    let length: usize = answer.header("content-length").map_or(0, |v| v.parse().unwrap());
    while buf.len() < head_end + length {
        let n = stream.read(&mut chunk).unwrap();
        assert!(n > 0, "closed inside the body");
        buf.extend_from_slice(&chunk[..n]);
    }
    let body = &buf[head_end..head_end + length];
    answer.body = serde_json::from_slice(body)
        .unwrap_or_else(|_| panic!("{} body is not JSON: {:?}", answer.head, String::from_utf8_lossy(body)));
    answer
}

/// Sends `request` on a new connection and reads the answer.
fn exchange(server: &Server, request: &[u8]) -> Answer {
    let mut stream = connect(server);
    stream.write_all(request).unwrap();
    read_answer(&mut stream)
}

/// Seconds until the server closes `stream` (EOF or reset), or None if it is still open after `limit`.
fn closed_within(stream: &mut TcpStream, limit: Duration) -> Option<f64> {
    let start = Instant::now();
    stream.set_read_timeout(Some(Duration::from_millis(100))).unwrap();
    let mut sink = [0u8; 4096];
    while start.elapsed() < limit {
        match stream.read(&mut sink) {
            Ok(0) => return Some(start.elapsed().as_secs_f64()),
            Ok(_) => {}
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {}
            Err(_) => return Some(start.elapsed().as_secs_f64()),
        }
    }
    None
}

fn healthz_ok(server: &Server) -> bool {
    let start = Instant::now();
    let ok = exchange(server, b"GET /healthz HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n").status == 200;
    ok && start.elapsed() < Duration::from_secs(2)
}

#[test]
fn slow_and_idle_clients_are_cut_and_others_are_served() {
    let (_dir, gallery) = base_gallery_copy();
    let flags = ["--header-read-timeout-s", "2", "--idle-timeout-s", "1", "--body-read-timeout-s", "2"];
    let server = Server::start(&gallery, &flags, None);

    // A connection that never sends a byte is closed after the idle timeout.
    let mut silent = connect(&server);
    let took = closed_within(&mut silent, Duration::from_secs(8)).expect("a silent connection was never closed");
    assert!((0.5..4.0).contains(&took), "closed after {took:.2} s");

    // A kept-alive connection is closed once idle after its answer.
    let mut kept = connect(&server);
    kept.write_all(b"GET /healthz HTTP/1.1\r\nhost: x\r\n\r\n").unwrap();
    assert_eq!(read_answer(&mut kept).status, 200);
    let took = closed_within(&mut kept, Duration::from_secs(8)).expect("an idle kept-alive connection stayed open");
    assert!(took < 4.0, "closed after {took:.2} s");

    // A header sent a line every 300 ms (never idle for a second) is cut by the header read timeout.
    let mut slow = connect(&server);
    slow.write_all(b"GET /healthz HTTP/1.1\r\n").unwrap();
    let mut writer = slow.try_clone().unwrap();
    let trickle = std::thread::spawn(move || {
        for i in 0..40 {
            std::thread::sleep(Duration::from_millis(300));
            if writer.write_all(format!("x-slow-{i}: y\r\n").as_bytes()).is_err() {
                return i;
            }
        }
        40
    });
    std::thread::sleep(Duration::from_millis(500));
    assert!(healthz_ok(&server), "others are served while a header trickles");
    let took = closed_within(&mut slow, Duration::from_secs(10)).expect("a trickling header was never cut");
    assert!(took < 5.0, "cut after {took:.2} s");
    assert!(trickle.join().unwrap() < 40);

    // A body sent 10 bytes every 200 ms is answered 408 `body_timeout`, and its connection closed.
    let mut body = connect(&server);
    body.write_all(
        b"POST /v1/localize HTTP/1.1\r\nhost: x\r\ncontent-type: image/jpeg\r\ncontent-length: 100000\r\n\r\n",
    )
    .unwrap();
    let mut writer = body.try_clone().unwrap();
    std::thread::spawn(move || {
        for _ in 0..100 {
            std::thread::sleep(Duration::from_millis(200));
            if writer.write_all(&[0xFF; 10]).is_err() {
                return;
            }
        }
    });
    let start = Instant::now();
    let answer = read_answer(&mut body);
    assert_eq!((answer.status, answer.code()), (408, "body_timeout"), "{}", answer.body);
    assert!(start.elapsed() < Duration::from_secs(6), "answered after {:?}", start.elapsed());
    assert!(closed_within(&mut body, Duration::from_secs(4)).is_some(), "the connection stays open after a 408");
    assert!(healthz_ok(&server));
}

#[test]
fn the_connection_limit_refuses_the_excess_at_once_and_idle_ones_make_room() {
    let (_dir, gallery) = base_gallery_copy();
    let flags = ["--max-connections", "60", "--idle-timeout-s", "2", "--header-read-timeout-s", "30"];
    let server = Server::start(&gallery, &flags, None);
    // 60 idle connections fill the server (few, so that opening them takes far less than the 1 s
    // a connection must be open before it may be cut to make room; 200 once took over 0.7 s on 2
    // loaded cores). While they are young, more are each refused with a JSON 503.
    let opened = Instant::now();
    let idle: Vec<TcpStream> = (0..60).map(|_| connect(&server)).collect();
    let mut refused = 0;
    while refused < 20 && opened.elapsed() < Duration::from_millis(700) {
        let mut extra = connect(&server);
        let _ = extra.write_all(b"GET /healthz HTTP/1.1\r\nhost: x\r\n\r\n");
        let answer = read_answer(&mut extra);
        assert_eq!((answer.status, answer.code()), (503, "too_many_connections"), "{}", answer.body);
        assert_eq!(answer.header("retry-after").as_deref(), Some("1"));
        refused += 1;
    }
    assert!(refused > 0, "opening 60 connections took {:?}", opened.elapsed());
    // Once they are older, each new connection takes the place of one of them.
    std::thread::sleep(Duration::from_millis(1000));
    for _ in 0..50 {
        assert!(healthz_ok(&server), "a new connection found no room beside idle ones");
    }
    // The idle ones are closed by the idle timeout.
    let start = Instant::now();
    let mut idle = idle;
    while !idle.is_empty() {
        assert!(start.elapsed() < Duration::from_secs(8), "idle connections still open after the idle timeout");
        idle.retain_mut(|stream| closed_within(stream, Duration::from_millis(50)).is_none());
    }
    // Many connections below the limit starve nobody.
    let open: Vec<TcpStream> = (0..45).map(|_| connect(&server)).collect();
    assert!(healthz_ok(&server));
    drop(open);
}

#[test]
fn sigterm_is_not_held_by_a_half_sent_header() {
    let (_dir, gallery) = base_gallery_copy();
    let flags = ["--shutdown-timeout-s", "2", "--header-read-timeout-s", "120", "--idle-timeout-s", "120"];
    let mut server = Server::start(&gallery, &flags, None);
    let mut half = connect(&server);
    half.write_all(b"GET /healthz HTTP/1.1\r\nhost: x\r\nx-half").unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let start = Instant::now();
    let _ = std::process::Command::new("kill").arg("-TERM").arg(server.child.id().to_string()).status();
    let status = loop {
        if let Some(status) = server.child.try_wait().unwrap() {
            break status;
        }
        assert!(start.elapsed() < Duration::from_secs(15), "SIGTERM did not end the server within 15 s");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert_eq!(status.code(), Some(0));
    assert!(start.elapsed() < Duration::from_secs(8), "stopped after {:?}", start.elapsed());
}

#[test]
fn bodies_are_refused_before_they_are_read() {
    let (_dir, gallery) = base_gallery_copy();
    let server = Server::start(&gallery, &["--queue-depth", "0", "--encode-workers", "1"], Some(ADMIN_TOKEN));

    // An impossible Content-Length is a 413 at once, on both upload routes.
    for (path, auth) in
        [("/v1/localize", String::new()), ("/v1/admin/panoramas", format!("authorization: Bearer {ADMIN_TOKEN}\r\n"))]
    {
        let start = Instant::now();
        let answer = exchange(
            &server,
            format!("POST {path} HTTP/1.1\r\nhost: x\r\n{auth}content-type: image/jpeg\r\ncontent-length: 1000000000000000\r\n\r\nab")
                .as_bytes(),
        );
        assert_eq!((answer.status, answer.code()), (413, "payload_too_large"), "{path}: {}", answer.body);
        assert!(start.elapsed() < Duration::from_secs(2), "{path}: answered after {:?}", start.elapsed());
    }

    // An upload whose body trickles holds no place: a photo sent beside it is served.
    let mut holder = connect(&server);
    holder
        .write_all(b"POST /v1/localize HTTP/1.1\r\nhost: x\r\ncontent-type: image/jpeg\r\ncontent-length: 200000\r\n\r\n\xFF\xD8")
        .unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let photo = common::server::rendered_view(&common::geovisio_panoramas()[0], 30.0);
    let (status, _, body) = server.request("POST", "/v1/localize", Some("image/jpeg"), None, &photo);
    assert_eq!(status, 200, "a photo beside a trickled body (one place in all): {}", String::from_utf8_lossy(&body));
    drop(holder);
}

#[test]
fn the_http_layers_own_errors_are_json() {
    let (_dir, gallery) = base_gallery_copy();
    let server = Server::start(&gallery, &[], Some(ADMIN_TOKEN));
    let long_uri = format!("GET /v1/panoramas?bbox={} HTTP/1.1\r\nhost: x\r\n\r\n", "1".repeat(70_000));
    // More headers than hyper takes (100). One over 128 KiB is a 431 too, but a single read can take more
    // than the limit and parse it whole, and a client still sending when the server closes may be reset.
    let many_headers = format!(
        "GET /healthz HTTP/1.1\r\nhost: x\r\n{}\r\n",
        (0..150).map(|i| format!("x-h{i}: v\r\n")).collect::<String>()
    );
    let cases: Vec<(&str, Vec<u8>, u16, &str)> = vec![
        (
            "a path id that is not UTF-8",
            b"GET /v1/panoramas/%FF%FE HTTP/1.1\r\nhost: x\r\n\r\n".to_vec(),
            400,
            "bad_request",
        ),
        ("a bad request line", b"BLAH\r\n\r\n".to_vec(), 400, "bad_request"),
        ("a malformed header", b"GET /healthz HTTP/1.1\r\nhost x\r\n\r\n".to_vec(), 400, "bad_request"),
        ("a 70 kB URI", long_uri.into_bytes(), 414, "uri_too_long"),
        ("150 headers", many_headers.into_bytes(), 431, "headers_too_large"),
        (
            "a wrong method",
            b"PUT /healthz HTTP/1.1\r\nhost: x\r\ncontent-length: 0\r\n\r\n".to_vec(),
            405,
            "method_not_allowed",
        ),
    ];
    for (name, request, status, code) in cases {
        let answer = exchange(&server, &request);
        assert_eq!((answer.status, answer.code()), (status, code), "{name}: {} {}", answer.head, answer.body);
        assert!(answer.header("content-type").is_some_and(|t| t.starts_with("application/json")), "{name}");
    }

    // A 401 names the scheme to use.
    let answer = exchange(&server, b"GET /v1/admin/jobs/1 HTTP/1.1\r\nhost: x\r\nauthorization: Bearer nope\r\n\r\n");
    assert_eq!((answer.status, answer.code()), (401, "unauthorized"));
    assert_eq!(answer.header("www-authenticate").as_deref(), Some(r#"Bearer realm="panoloc""#));
    assert!(healthz_ok(&server));
}

#[test]
fn a_tiny_image_is_refused_as_a_panorama_or_a_photo() {
    let (_dir, gallery) = base_gallery_copy();
    let server = Server::start(&gallery, &[], Some(ADMIN_TOKEN));
    let jpeg = |w: u32, h: u32| {
        let mut out = Vec::new();
        image::RgbImage::from_pixel(w, h, image::Rgb([90, 120, 200]))
            .write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Jpeg)
            .unwrap();
        out
    };
    for (w, h) in [(2, 1), (256, 128)] {
        let (ct, body) = common::server::multipart(&[("lat", "1"), ("lon", "2")], Some((&jpeg(w, h), "image/jpeg")));
        let (status, _, reply) = server.request("POST", "/v1/admin/panoramas", Some(&ct), Some(ADMIN_TOKEN), &body);
        let reply: Value = serde_json::from_slice(&reply).unwrap();
        assert_eq!((status, reply["error"]["code"].as_str()), (400, Some("image_too_small")), "{w}x{h}: {reply}");
    }
    let (status, _, reply) = server.request("POST", "/v1/localize", Some("image/jpeg"), None, &jpeg(1, 1));
    let reply: Value = serde_json::from_slice(&reply).unwrap();
    assert_eq!((status, reply["error"]["code"].as_str()), (400, Some("image_too_small")), "{reply}");
    let (status, _) = server.json("/readyz");
    assert_eq!(status, 200);
}
