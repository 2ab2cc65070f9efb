//! The image route under hostile clients (issue 33): a flood of renders with every key a cache
//! could be defeated by never takes a photo's place in the encode pool; slow readers of the stored
//! image hold a chunk each, not the image; answers are private with a strong ETag and revalidate
//! with 304; a read-only follower answers 404 for an image its writer purged. Each test starts
//! the real `panoloc serve` on loopback.

mod common;

use std::io::Write;
use std::net::TcpStream;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use common::server::{ADMIN_TOKEN, Server, base_gallery_copy, error_code, rendered_view};
use common::{Lcg, geovisio};
use serde_json::Value;

/// (id, width, window count) of each panorama served.
fn panoramas(server: &Server) -> Vec<(i64, u64, u64)> {
    let (status, list) = server.json("/v1/panoramas");
    assert_eq!(status, 200);
    list["panoramas"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| (p["id"].as_i64().unwrap(), p["width"].as_u64().unwrap(), p["window_count"].as_u64().unwrap()))
        .collect()
}

fn header(headers: &ureq::http::HeaderMap, name: &str) -> Option<String> {
    headers.get(name).map(|v| v.to_str().unwrap().to_string())
}

/// 12 clients loop on thumbnails and window views of every panorama, with a random `max_width`
/// (16-8192) and window each time, while one honest client localizes photos one after another:
/// the renders have a pool of their own, so every honest photo finds a free encode worker (200),
/// and a render refused is a 503 `overloaded` with Retry-After, never another failure.
#[test]
fn a_flood_of_renders_never_takes_a_photos_place() {
    let (_dir, gallery) = base_gallery_copy();
    let server = Arc::new(Server::start(&gallery, &["--encode-workers", "1", "--queue-depth", "16"], None));
    let targets = panoramas(&server);
    assert_eq!(targets.len(), 4);
    let photo = rendered_view(&geovisio("1.jpg"), 90.0);
    let stop = Arc::new(AtomicBool::new(false));
    let flooders: Vec<_> = (0..12u64)
        .map(|seed| {
            let (server, stop, targets) = (Arc::clone(&server), Arc::clone(&stop), targets.clone());
            std::thread::spawn(move || {
                let mut rng = Lcg(seed + 1);
                let (mut served, mut refused) = (0, 0);
                while !stop.load(Ordering::Relaxed) {
                    let (id, _, windows) = targets[(rng.next_f64() * targets.len() as f64) as usize];
                    let width = rng.range(16.0, 8193.0) as u32;
                    let path = if rng.next_f64() < 0.5 {
                        format!("/v1/panoramas/{id}/image?max_width={width}")
                    } else {
                        let k = (rng.next_f64() * windows as f64) as u64;
                        format!("/v1/panoramas/{id}/image?window={k}&max_width={width}")
                    };
                    let (status, headers, body) = server.get(&path).unwrap();
                    match status {
                        200 => served += 1,
                        503 => {
                            let body: Value = serde_json::from_slice(&body).unwrap();
                            assert_eq!(error_code(&body), "overloaded", "{path}: {body}");
                            assert!(header(&headers, "retry-after").is_some(), "{path}: 503 without Retry-After");
                            refused += 1;
                        }
                        other => panic!("{path}: {other} {}", String::from_utf8_lossy(&body)),
                    }
                }
                (served, refused)
            })
        })
        .collect();
    // Let the flood fill the render pool before the first photo.
    std::thread::sleep(Duration::from_secs(2));
    let mut honest = Vec::new();
    for _ in 0..6 {
        let (status, _, body) = server.request("POST", "/v1/localize", Some("image/jpeg"), None, &photo);
        honest.push((status, String::from_utf8_lossy(&body).chars().take(200).collect::<String>()));
    }
    stop.store(true, Ordering::Relaxed);
    let (mut served, mut refused) = (0, 0);
    for flooder in flooders {
        let (s, r) = flooder.join().unwrap();
        served += s;
        refused += r;
    }
    eprintln!(
        "renders: {served} served, {refused} refused; honest: {:?}",
        honest.iter().map(|h| h.0).collect::<Vec<_>>()
    );
    for (status, body) in &honest {
        assert_eq!(*status, 200, "an honest photo was refused under a render flood: {body}");
    }
    assert!(served > 0, "no render was served");
}

/// Images are `private` with a short max-age and a strong ETag (the image's sha256 and the
/// rendition), `If-None-Match` answers 304, and every `max_width` rounds down to one of a few
/// widths, so 24 different widths are one rendition (one ETag, one render).
#[test]
fn image_answers_are_private_carry_an_etag_and_revalidate_with_304() {
    let (_dir, gallery) = base_gallery_copy();
    let server = Server::start(&gallery, &[], None);
    let (id, width, _) = panoramas(&server)[0];
    let stored = std::fs::read(geovisio("1.jpg")).unwrap();

    let (status, headers, body) = server.get(&format!("/v1/panoramas/{id}/image")).unwrap();
    assert_eq!(status, 200);
    assert_eq!(header(&headers, "cache-control").as_deref(), Some("private, max-age=300"));
    assert_eq!(header(&headers, "content-type").as_deref(), Some("image/jpeg"));
    assert_eq!(header(&headers, "content-length"), Some(body.len().to_string()));
    let etag = header(&headers, "etag").expect("an ETag");
    assert!(etag.starts_with('"') && etag.ends_with('"') && !etag.starts_with("W/"), "a strong ETag: {etag}");
    // Panorama ids follow index order, so the first is geovisio 1, served byte for byte.
    assert_eq!(body, stored, "the stored file, byte for byte");

    let revalidate = |path: &str, tag: &str| {
        let request = ureq::http::Request::get(server.url(path)).header("if-none-match", tag).body(()).unwrap();
        let mut r = server.agent.run(request).unwrap();
        let body = r.body_mut().read_to_vec().unwrap();
        (r.status().as_u16(), header(r.headers(), "etag"), body.len())
    };
    let path = format!("/v1/panoramas/{id}/image");
    assert_eq!(revalidate(&path, &etag), (304, Some(etag.clone()), 0));
    assert_eq!(revalidate(&path, &format!("\"other\", W/{etag}")).0, 304);
    assert_eq!(revalidate(&path, "\"other\"").0, 200);

    let mut thumbs = std::collections::HashSet::new();
    for w in 1000..1024 {
        let (status, headers, body) = server.get(&format!("/v1/panoramas/{id}/image?max_width={w}")).unwrap();
        assert_eq!(status, 200, "max_width={w}");
        assert_eq!(header(&headers, "cache-control").as_deref(), Some("private, max-age=300"));
        let decoded = image::load_from_memory(&body).unwrap();
        assert!(decoded.width() <= w && decoded.width() * 3 >= w * 2, "max_width={w}: {} wide", decoded.width());
        thumbs.insert((header(&headers, "etag").unwrap(), body));
    }
    assert_eq!(thumbs.len(), 1, "max_width 1000-1023 is one rendition");
    let (thumb_tag, _) = thumbs.into_iter().next().unwrap();
    assert_ne!(thumb_tag, etag);
    assert_eq!(revalidate(&format!("/v1/panoramas/{id}/image?max_width=1010"), &thumb_tag).0, 304);
    // A max_width the panorama fits is the stored file itself.
    let (_, headers, _) = server.get(&format!("/v1/panoramas/{id}/image?max_width={}", width.min(8192))).unwrap();
    assert_eq!(header(&headers, "etag"), Some(etag.clone()));
    let (status, headers, _) = server.get(&format!("/v1/panoramas/{id}/image?window=1")).unwrap();
    assert_eq!(status, 200);
    let window_tag = header(&headers, "etag").unwrap();
    assert!(window_tag != etag && window_tag != thumb_tag, "{window_tag}");
}

/// VmRSS of a process, bytes.
fn rss_bytes(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let kb: u64 = status
        .lines()
        .find(|l| l.starts_with("VmRSS:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse().ok())
        .unwrap();
    kb << 10
}

/// A connection whose receive buffer is 4 KiB (set before connecting, so the window stays small).
fn small_window_connection(addr: &str) -> TcpStream {
    use std::os::fd::FromRawFd;
    let addr: std::net::SocketAddrV4 = addr.parse().unwrap();
    // SAFETY: a fresh socket, handed to TcpStream (which closes it) once connected.
    unsafe {
        let fd = libc::socket(libc::AF_INET, libc::SOCK_STREAM, 0);
        assert!(fd >= 0);
        let size: libc::c_int = 4096;
        let set = libc::setsockopt(
            fd,
            libc::SOL_SOCKET,
            libc::SO_RCVBUF,
            (&size as *const libc::c_int).cast(),
            std::mem::size_of::<libc::c_int>() as libc::socklen_t,
        );
        assert_eq!(set, 0);
        let sockaddr = libc::sockaddr_in {
            sin_family: libc::AF_INET as libc::sa_family_t,
            sin_port: addr.port().to_be(),
            sin_addr: libc::in_addr { s_addr: u32::from(*addr.ip()).to_be() },
            sin_zero: [0; 8],
        };
        let connected = libc::connect(
            fd,
            (&sockaddr as *const libc::sockaddr_in).cast(),
            std::mem::size_of::<libc::sockaddr_in>() as libc::socklen_t,
        );
        assert_eq!(connected, 0, "{}", std::io::Error::last_os_error());
        TcpStream::from_raw_fd(fd)
    }
}

/// 24 clients ask for the whole stored image and never read: the server streams it from the
/// file, so each grows its RSS by under a quarter of the image (a whole copy each before).
#[test]
fn slow_readers_of_a_stored_image_hold_a_chunk_each_not_the_image() {
    const READERS: usize = 24;
    let (_dir, gallery) = base_gallery_copy();
    // A long idle timeout: this test is about memory, not about cutting stalled readers.
    let server = Server::start(&gallery, &["--idle-timeout-s", "120"], None);
    let (id, _, _) = panoramas(&server)[0];
    let path = format!("/v1/panoramas/{id}/image");
    let (status, _, whole) = server.get(&path).unwrap();
    assert_eq!(status, 200);
    let size = whole.len() as u64;
    assert!(size > 1 << 20, "the test needs an image of megabytes: {size} B");
    let pid = server.child.id();
    std::thread::sleep(Duration::from_millis(500));
    let before = rss_bytes(pid);
    let addr = server.base.strip_prefix("http://").unwrap().to_string();
    let readers: Vec<TcpStream> = (0..READERS)
        .map(|_| {
            let mut stream = small_window_connection(&addr);
            stream.write_all(format!("GET {path} HTTP/1.1\r\nhost: x\r\n\r\n").as_bytes()).unwrap();
            stream
        })
        .collect();
    // Every reader's answer is under way (the server has read each file, or begun to), and none is read.
    let start = Instant::now();
    let mut peak = before;
    while start.elapsed() < Duration::from_secs(3) {
        peak = peak.max(rss_bytes(pid));
        std::thread::sleep(Duration::from_millis(100));
    }
    let growth = peak.saturating_sub(before);
    eprintln!(
        "image {:.1} MB; RSS {:.1} MB before, peak {:.1} MB with {READERS} stalled readers (+{:.1} MB)",
        size as f64 / 1e6,
        before as f64 / 1e6,
        peak as f64 / 1e6,
        growth as f64 / 1e6
    );
    // Each stalled answer holds a chunk and hyper's write buffer (about 0.3 MB seen here), not the image.
    assert!(
        growth < READERS as u64 * size / 4,
        "{READERS} stalled readers grew RSS by {growth} B, {:.2} images of {size} B each",
        growth as f64 / size as f64 / READERS as f64
    );
    drop(readers);
    // And the server still serves.
    assert_eq!(server.get("/healthz").unwrap().0, 200);
}

/// A `--read-only` server beside a writer that deleted and then compacted a panorama (its image
/// file purged) still holds the panorama in its frozen view: its image is 404, not 500.
#[test]
fn a_read_only_follower_answers_404_for_an_image_its_writer_purged() {
    let (_dir, gallery) = base_gallery_copy();
    let writer = Server::start(&gallery, &[], Some(ADMIN_TOKEN));
    let follower = Server::start(&gallery, &["--read-only", "--follow-ms", "0"], None);
    let (victim, _, _) = panoramas(&writer)[1];
    let (status, _, reply) =
        writer.request("DELETE", &format!("/v1/admin/panoramas/{victim}"), None, Some(ADMIN_TOKEN), b"");
    assert_eq!(status, 200, "{}", String::from_utf8_lossy(&reply));
    assert!(writer.terminate().success());
    let images = || walk_files(&gallery.join("images"));
    let before = images();
    let out = common::server::panoloc().args(["gallery", "compact", "--gallery"]).arg(&gallery).output().unwrap();
    assert!(out.status.success(), "gallery compact: {}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(images(), before - 1, "compaction purged the deleted panorama's image");

    assert_eq!(follower.json(&format!("/v1/panoramas/{victim}")).0, 200, "the frozen view still holds it");
    for query in ["", "?max_width=64", "?window=0"] {
        let (status, body) = follower.json(&format!("/v1/panoramas/{victim}/image{query}"));
        assert_eq!(status, 404, "{query}: {body}");
        assert_eq!(error_code(&body), "not_found", "{query}: {body}");
    }
    let (live, _, _) = panoramas(&follower)[0];
    assert_eq!(follower.get(&format!("/v1/panoramas/{live}/image?max_width=64")).unwrap().0, 200);
}

fn walk_files(dir: &std::path::Path) -> usize {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| {
            let e = e.unwrap();
            if e.file_type().unwrap().is_dir() { walk_files(&e.path()) } else { 1 }
        })
        .sum()
}
