//! Soak (issue 17): mixed localize and admin ingest (upload, then delete) against the real binary
//! for `PANOLOC_SOAK_S` seconds (60 by default): the server's RSS and open descriptors
//! (/proc/PID/status, /proc/PID/fd) stay flat within generous bounds. The slope of a longer run is
//! in docs/RELIABILITY.md (`PANOLOC_SOAK_S=600 cargo test --release --test soak -- --nocapture`).

mod common;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use common::server::{ADMIN_TOKEN, Server, base_gallery_copy, multipart, rendered_view};
use serde_json::Value;

/// (RSS MB, open descriptors) of a process.
fn footprint(pid: u32) -> (f64, usize) {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let rss_kb: f64 = status
        .lines()
        .find(|l| l.starts_with("VmRSS:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse().ok())
        .unwrap();
    let fds = std::fs::read_dir(format!("/proc/{pid}/fd")).unwrap().count();
    (rss_kb / 1024.0, fds)
}

/// Least-squares slope of (x, y).
fn slope(points: &[(f64, f64)]) -> f64 {
    let n = points.len() as f64;
    let (mx, my) = (points.iter().map(|p| p.0).sum::<f64>() / n, points.iter().map(|p| p.1).sum::<f64>() / n);
    let num: f64 = points.iter().map(|(x, y)| (x - mx) * (y - my)).sum();
    let den: f64 = points.iter().map(|(x, _)| (x - mx).powi(2)).sum();
    if den == 0.0 { 0.0 } else { num / den }
}

#[test]
fn rss_and_descriptors_stay_flat_under_mixed_localize_and_ingest() {
    let seconds: u64 = std::env::var("PANOLOC_SOAK_S").ok().and_then(|s| s.parse().ok()).unwrap_or(60);
    let (_dir, gallery) = base_gallery_copy();
    let server = Arc::new(Server::start(&gallery, &[], Some(ADMIN_TOKEN)));
    let pid = server.child.id();
    let photo = Arc::new(rendered_view(&common::geovisio_panoramas()[1], 120.0));
    let (ct, body) = multipart(&[], Some((&photo, "image/jpeg")));
    let (status, _, _) = server.request("POST", "/v1/localize", Some(&ct), None, &body);
    assert_eq!(status, 200);

    let stop = Arc::new(AtomicBool::new(false));
    let (served, refused, uploaded, deleted) = (
        Arc::new(AtomicUsize::new(0)),
        Arc::new(AtomicUsize::new(0)),
        Arc::new(AtomicUsize::new(0)),
        Arc::new(AtomicUsize::new(0)),
    );
    let mut threads = Vec::new();
    for _ in 0..2 {
        let (server, stop, served, refused) = (server.clone(), stop.clone(), served.clone(), refused.clone());
        let (ct, body) = (ct.clone(), body.clone());
        threads.push(std::thread::spawn(move || {
            while !stop.load(Ordering::SeqCst) {
                let (status, _, reply) = server.request("POST", "/v1/localize", Some(&ct), None, &body);
                match status {
                    200 => served.fetch_add(1, Ordering::SeqCst),
                    503 => {
                        std::thread::sleep(Duration::from_millis(200));
                        refused.fetch_add(1, Ordering::SeqCst)
                    }
                    _ => panic!("localize: {status} {}", String::from_utf8_lossy(&reply)),
                };
            }
        }));
    }
    {
        // Admin: a new small panorama, indexed, then deleted (a tombstone), over and over.
        let (server, stop, uploaded, deleted) = (server.clone(), stop.clone(), uploaded.clone(), deleted.clone());
        threads.push(std::thread::spawn(move || {
            let mut rng = common::Lcg(99);
            while !stop.load(Ordering::SeqCst) {
                let pano = image::RgbImage::from_fn(1024, 512, |_, _| {
                    image::Rgb([(rng.next_f64() * 255.0) as u8, (rng.next_f64() * 255.0) as u8, 70])
                });
                let mut jpeg = Vec::new();
                pano.write_to(&mut std::io::Cursor::new(&mut jpeg), image::ImageFormat::Jpeg).unwrap();
                let (ct, form) = multipart(&[("lat", "1"), ("lon", "2")], Some((&jpeg, "image/jpeg")));
                let (status, _, reply) =
                    server.request("POST", "/v1/admin/panoramas?wait=true", Some(&ct), Some(ADMIN_TOKEN), &form);
                if status == 503 {
                    std::thread::sleep(Duration::from_millis(500));
                    continue;
                }
                let job: Value = serde_json::from_slice(&reply).unwrap();
                assert!(status == 200 || status == 202, "upload: {status} {job}");
                uploaded.fetch_add(1, Ordering::SeqCst);
                if job["state"] == "done" {
                    let id = job["panorama_id"].as_i64().unwrap();
                    let (status, _, reply) =
                        server.request("DELETE", &format!("/v1/admin/panoramas/{id}"), None, Some(ADMIN_TOKEN), b"");
                    assert_eq!(status, 200, "{}", String::from_utf8_lossy(&reply));
                    deleted.fetch_add(1, Ordering::SeqCst);
                }
            }
        }));
    }

    let start = Instant::now();
    let mut samples = Vec::new();
    while start.elapsed() < Duration::from_secs(seconds) {
        // Often enough to catch each tooth's peak and trough (an ingest takes seconds).
        std::thread::sleep(Duration::from_millis(500));
        let (rss, fds) = footprint(pid);
        samples.push((start.elapsed().as_secs_f64(), rss, fds));
    }
    stop.store(true, Ordering::SeqCst);
    for t in threads {
        t.join().unwrap();
    }
    let (served, refused, uploaded, deleted) = (
        served.load(Ordering::SeqCst),
        refused.load(Ordering::SeqCst),
        uploaded.load(Ordering::SeqCst),
        deleted.load(Ordering::SeqCst),
    );

    // After a warm-up (the first quarter: the first ingest's and search's allocations), flat. Each
    // ingest encodes a whole plan (64 windows) and frees it, so RSS is a sawtooth; a leak raises
    // every tooth, so compare the later half's peaks and troughs with the earlier half's. The
    // troughs hold only because the server fixes glibc's mmap threshold (api::memory): with
    // glibc's default the encoder's freed tensors stayed in the heaps, and in CI troughs climbed
    // 245 -> 304 and 182 -> 255 MB, peaks 473 -> 568 MB, without any leak.
    let warm: Vec<&(f64, f64, usize)> = samples.iter().filter(|s| s.0 >= seconds as f64 / 4.0).collect();
    let (early, late) = warm.split_at(warm.len() / 2);
    let peak = |half: &[&(f64, f64, usize)]| half.iter().map(|s| s.1).fold(0.0, f64::max);
    let trough = |half: &[&(f64, f64, usize)]| half.iter().map(|s| s.1).fold(f64::INFINITY, f64::min);
    let (early_peak, late_peak) = (peak(early), peak(late));
    let (early_trough, late_trough) = (trough(early), trough(late));
    let (base_rss, base_fds) = (warm[0].1, warm[0].2);
    let max_rss = warm.iter().map(|s| s.1).fold(0.0, f64::max);
    let max_fds = warm.iter().map(|s| s.2).max().unwrap();
    let rss_slope = slope(&warm.iter().map(|s| (s.0 / 60.0, s.1)).collect::<Vec<_>>());
    let fd_slope = slope(&warm.iter().map(|s| (s.0 / 60.0, s.2 as f64)).collect::<Vec<_>>());
    println!(
        "soak {seconds} s: {served} localized, {refused} refused (503), {uploaded} uploaded, {deleted} deleted; \
         RSS {base_rss:.0} -> max {max_rss:.0} MB ({rss_slope:+.1} MB/min after warm-up; peak {early_peak:.0} -> \
         {late_peak:.0}, trough {early_trough:.0} -> {late_trough:.0} MB, earlier half -> later half), \
         descriptors {base_fds} -> max {max_fds} ({fd_slope:+.2}/min)"
    );
    for (t, rss, fds) in samples.iter().step_by(4) {
        println!("  {t:6.1} s  {rss:7.1} MB  {fds} fds");
    }
    assert!(served > 0 && uploaded > 0, "the soak did nothing");
    assert!(late_peak < early_peak * 1.1 + 30.0, "RSS peaks grew from {early_peak:.0} to {late_peak:.0} MB");
    assert!(late_trough < early_trough * 1.1 + 30.0, "RSS troughs grew from {early_trough:.0} to {late_trough:.0} MB");
    assert!(max_fds <= base_fds + 30, "descriptors grew from {base_fds} to {max_fds}");
    assert_eq!(server.json("/healthz").0, 200);
}
