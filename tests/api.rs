//! The HTTP service end to end: a real `panoloc serve` on loopback, real galleries and real
//! photos rendered from the geovisio panoramas.

mod common;

use std::time::{Duration, Instant};

use common::server::{
    ADMIN_TOKEN, BaseGallery, Part, Server, StoreKind, base_gallery_copy, error_code, eventually, multipart,
    multipart_parts, rendered_view,
};
use serde_json::Value;

fn localize(server: &Server, photo: &[u8], fields: &[(&str, &str)]) -> (u16, Value) {
    let (ct, body) = multipart(fields, Some((photo, "image/jpeg")));
    let (status, _, body) = server.request("POST", "/v1/localize", Some(&ct), None, &body);
    (status, serde_json::from_slice(&body).unwrap_or_else(|_| panic!("not JSON: {}", String::from_utf8_lossy(&body))))
}

/// The panorama id the gallery gave each of geovisio 1-4 (in index order).
fn ids_by_file(server: &Server) -> Vec<i64> {
    let (status, list) = server.json("/v1/panoramas");
    assert_eq!(status, 200);
    let mut ids: Vec<i64> = list["panoramas"].as_array().unwrap().iter().map(|p| p["id"].as_i64().unwrap()).collect();
    ids.sort();
    ids
}

/// Runs each named test over both stores with the same assertions, as `NAME::embedded` and
/// `NAME::postgres` (the latter skipped without a test server, and failing instead under
/// PANOLOC_REQUIRE_POSTGRES=1, as in CI).
macro_rules! over_both_stores {
    ($($name:ident),* $(,)?) => {$(
        mod $name {
            #[test]
            fn embedded() {
                super::$name(super::StoreKind::Embedded)
            }
            #[test]
            fn postgres() {
                super::$name(super::StoreKind::Postgres)
            }
        }
    )*};
}

over_both_stores!(
    localize_returns_the_panorama_a_view_was_rendered_from,
    admin_ingest_needs_the_token_then_indexes_and_deletes,
    a_partial_panorama_upload_declares_its_coverage,
    a_kill_during_ingest_loses_no_acknowledged_upload,
    a_panorama_deleted_while_its_job_runs_never_becomes_searchable,
);

fn localize_returns_the_panorama_a_view_was_rendered_from(store: StoreKind) {
    let Some(base) = BaseGallery::copy(store, "localize_returns_the_panorama_a_view_was_rendered_from") else { return };
    let server = base.serve(&[], None);
    let ids = ids_by_file(&server);
    assert_eq!(ids.len(), 4);
    let panoramas = common::geovisio_panoramas();
    let spec = common::openapi::Spec::load();
    let mut own_first = 0;
    let mut total = 0;
    for (k, (path, id)) in panoramas.iter().zip(&ids).enumerate() {
        for yaw in [40.0 + 25.0 * k as f64, 220.0 + 25.0 * k as f64] {
            let (status, answer) = localize(&server, &rendered_view(path, yaw), &[("top_n", "3")]);
            assert_eq!(status, 200, "{answer}");
            spec.validate_response("/v1/localize", "post", 200, &answer);
            let results = answer["results"].as_array().unwrap();
            assert_eq!(results.len(), 3);
            let top = &results[0];
            total += 1;
            // Re-ranked over either store: the local features are kept in the store.
            assert!(top["inliers"].as_u64().is_some(), "not re-ranked: {top}");
            if top["panorama_id"].as_i64() == Some(*id) {
                own_first += 1;
                assert!(top["inliers"].as_u64() > Some(0), "no verified match with its own panorama: {top}");
                // Yaw within half a stride (11.25°) of the rendered yaw.
                let err = (top["yaw_deg"].as_f64().unwrap() - yaw).rem_euclid(360.0);
                assert!(err.min(360.0 - err) < 11.25, "yaw {} vs {yaw}", top["yaw_deg"]);
            }
            // The default configuration has a built-in calibration, so confidence is a probability.
            let c = top["confidence"].as_f64().unwrap_or_else(|| panic!("no confidence: {top}"));
            assert!((0.0..=1.0).contains(&c), "{top}");
        }
    }
    assert!(own_first >= total - 1, "{own_first} of {total} views found their own panorama first");

    // A raw image/jpeg body with the fields in the query string, and a GPS prior around panorama 1.
    let (status, p1) = server.json(&format!("/v1/panoramas/{}", ids[0]));
    assert_eq!(status, 200);
    spec.validate_response("/v1/panoramas/{id}", "get", 200, &p1);
    let photo = rendered_view(&panoramas[0], 100.0);
    let q = format!("/v1/localize?top_n=2&lat={}&lon={}&radius_m=1", p1["lat"], p1["lon"]);
    let (status, _, body) = server.request("POST", &q, Some("image/jpeg"), None, &photo);
    assert_eq!(status, 200);
    let answer: Value = serde_json::from_slice(&body).unwrap();
    let results = answer["results"].as_array().unwrap();
    assert_eq!(results.len(), 1, "only panorama 1 lies within 1 m of itself: {answer}");
    assert_eq!(results[0]["panorama_id"].as_i64(), Some(ids[0]));

    // The read routes the web page uses.
    let (status, headers, jpeg) = server.get(&format!("/v1/panoramas/{}/image?max_width=512", ids[0])).unwrap();
    assert_eq!(status, 200);
    assert_eq!(headers["content-type"], "image/jpeg");
    let thumb = image::load_from_memory(&jpeg).unwrap();
    assert_eq!((thumb.width(), thumb.height()), (512, 256));
    let (status, _, view) = server.get(&format!("/v1/panoramas/{}/image?window=3", ids[0])).unwrap();
    assert_eq!(status, 200);
    assert_eq!(image::load_from_memory(&view).unwrap().width(), 224);
    let (status, body) = server.json(&format!("/v1/panoramas/{}/image?window=99", ids[0]));
    assert_eq!((status, error_code(&body)), (404, "not_found"));
    let (status, list) = server.json(&format!(
        "/v1/panoramas?bbox={},{},{},{}&limit=10",
        p1["lon"].as_f64().unwrap() - 1e-6,
        p1["lat"].as_f64().unwrap() - 1e-6,
        p1["lon"].as_f64().unwrap() + 1e-6,
        p1["lat"].as_f64().unwrap() + 1e-6
    ));
    assert_eq!(status, 200);
    spec.validate_response("/v1/panoramas", "get", 200, &list);
    assert_eq!(list["panoramas"][0]["id"].as_i64(), Some(ids[0]));

    // Operations.
    let (status, ready) = server.json("/readyz");
    assert_eq!(status, 200);
    spec.validate_response("/readyz", "get", 200, &ready);
    let (status, _, metrics) = server.get("/metrics").unwrap();
    assert_eq!(status, 200);
    let metrics = String::from_utf8(metrics).unwrap();
    assert!(
        metrics.contains(r#"panoloc_http_request_duration_seconds_count{route="/v1/localize",status="200"}"#),
        "{metrics}"
    );
    assert!(metrics.contains("panoloc_gallery_panoramas 4"), "{metrics}");
    let (status, body) = server.json("/no/such/route");
    assert_eq!((status, error_code(&body)), (404, "not_found"));
    assert_eq!(server.terminate().code(), Some(0), "SIGTERM ends the server cleanly");
}

fn admin_ingest_needs_the_token_then_indexes_and_deletes(store: StoreKind) {
    let Some(base) = BaseGallery::copy(store, "admin_ingest_needs_the_token_then_indexes_and_deletes") else { return };
    let server = base.serve(&[], Some(ADMIN_TOKEN));
    let spec = common::openapi::Spec::load();
    let pano5 = std::fs::read(&common::geovisio_panoramas()[4]).unwrap();
    let fields = [("lat", "48.8583"), ("lon", "2.2945"), ("heading_deg", "90"), ("external_id", "geovisio-5")];
    let (ct, body) = multipart(&fields, Some((&pano5, "image/jpeg")));

    // Small bodies: the server answers 401 before reading the body, and closes the connection.
    let (small_ct, small) = multipart(&fields, Some((&pano5[..1000], "image/jpeg")));
    let (status, _, reply) = server.request("POST", "/v1/admin/panoramas", Some(&small_ct), None, &small);
    assert_eq!(status, 401, "{}", String::from_utf8_lossy(&reply));
    let wrong = "x".repeat(ADMIN_TOKEN.len());
    let (status, _, _) = server.request("POST", "/v1/admin/panoramas", Some(&small_ct), Some(&wrong), &small);
    assert_eq!(status, 401);

    let (status, headers, reply) = server.request("POST", "/v1/admin/panoramas", Some(&ct), Some(ADMIN_TOKEN), &body);
    let job: Value = serde_json::from_slice(&reply).unwrap();
    assert_eq!(status, 202, "{job}");
    spec.validate_response("/v1/admin/panoramas", "post", 202, &job);
    let panorama_id = job["panorama_id"].as_i64().unwrap();
    let job_url = job["job_url"].as_str().unwrap().to_string();
    assert_eq!(headers["location"], job_url.as_str());

    // Poll the job until it is done.
    let start = Instant::now();
    let done = loop {
        let (status, _, body) = server.request("GET", &job_url, None, Some(ADMIN_TOKEN), b"");
        assert_eq!(status, 200);
        let job: Value = serde_json::from_slice(&body).unwrap();
        if job["state"] != "queued" {
            break job;
        }
        assert!(start.elapsed() < Duration::from_secs(120), "job still queued: {job}");
        std::thread::sleep(Duration::from_millis(100));
    };
    spec.validate_response("/v1/admin/jobs/{id}", "get", 200, &done);
    assert_eq!(done["state"], "done", "{done}");

    // Re-posting is idempotent: the same job and panorama, nothing new.
    let (status, _, again) =
        server.request("POST", "/v1/admin/panoramas?wait=true", Some(&ct), Some(ADMIN_TOKEN), &body);
    let again: Value = serde_json::from_slice(&again).unwrap();
    assert_eq!(status, 200, "{again}");
    assert_eq!((again["job_id"].clone(), again["panorama_id"].as_i64()), (job["job_id"].clone(), Some(panorama_id)));

    // Found by a view of it, with the heading it was given.
    let view = rendered_view(&common::geovisio_panoramas()[4], 200.0);
    let (status, answer) = localize(&server, &view, &[]);
    assert_eq!(status, 200);
    assert_eq!(answer["results"][0]["panorama_id"].as_i64(), Some(panorama_id), "{answer}");
    let heading = answer["results"][0]["window"]["heading_deg"].as_f64().unwrap();
    let yaw = answer["results"][0]["yaw_deg"].as_f64().unwrap();
    assert!(((90.0 + yaw - 180.0).rem_euclid(360.0) - heading).abs() < 1e-6);

    // A different image with the same external id conflicts.
    let other = reencoded(&common::geovisio_panoramas()[0], 75);
    let (ct2, body2) = multipart(&fields, Some((&other, "image/jpeg")));
    let (status, _, reply) = server.request("POST", "/v1/admin/panoramas", Some(&ct2), Some(ADMIN_TOKEN), &body2);
    assert_eq!(status, 409, "{}", String::from_utf8_lossy(&reply));

    // Delete: gone from search and from the read routes.
    let (status, _, _) = server.request("DELETE", &format!("/v1/admin/panoramas/{panorama_id}"), None, None, b"");
    assert_eq!(status, 401);
    let (status, _, reply) =
        server.request("DELETE", &format!("/v1/admin/panoramas/{panorama_id}"), None, Some(ADMIN_TOKEN), b"");
    assert_eq!(status, 200, "{}", String::from_utf8_lossy(&reply));
    let (_, answer) = localize(&server, &view, &[("top_n", "10")]);
    assert!(answer["results"].as_array().unwrap().iter().all(|r| r["panorama_id"].as_i64() != Some(panorama_id)));
    let (status, _) = server.json(&format!("/v1/panoramas/{panorama_id}"));
    assert_eq!(status, 404);
    let (status, _, _) =
        server.request("DELETE", &format!("/v1/admin/panoramas/{panorama_id}"), None, Some(ADMIN_TOKEN), b"");
    assert_eq!(status, 404);
}

#[test]
fn an_upload_that_is_no_full_panorama_or_has_a_bad_date_is_told_what_to_do() {
    let (_dir, gallery) = base_gallery_copy();
    let server = Server::start(&gallery, &[], Some(ADMIN_TOKEN));
    let post = |fields: &[(&str, &str)], image: &[u8]| {
        let (ct, body) = multipart(fields, Some((image, "image/jpeg")));
        let (status, _, reply) = server.request("POST", "/v1/admin/panoramas", Some(&ct), Some(ADMIN_TOKEN), &body);
        (status, serde_json::from_slice::<Value>(&reply).unwrap())
    };
    let position = [("lat", "49.0069"), ("lon", "1.9192")];
    // 3:1 without declared coverage; the answer names the upload's coverage fields.
    let strip = image::RgbImage::from_pixel(1536, 512, image::Rgb([90, 120, 150]));
    let mut jpeg = Vec::new();
    strip.write_to(&mut std::io::Cursor::new(&mut jpeg), image::ImageFormat::Jpeg).unwrap();
    let (status, answer) = post(&position, &jpeg);
    assert_eq!((status, error_code(&answer)), (400, "invalid_panorama"), "{answer}");
    let message = answer["error"]["message"].as_str().unwrap();
    assert!(message.contains("uploaded image is 1536x512") && message.contains("2:1"), "{message}");
    assert!(message.contains("h_coverage_deg") && message.contains("v_coverage_deg"), "{message}");
    assert!(!message.contains("manifest"), "the upload's own fields, not a manifest: {message}");
    // captured_at must be a date (stored in one form); anything else is refused before decoding.
    let pano5 = std::fs::read(&common::geovisio_panoramas()[4]).unwrap();
    let (status, answer) = post(&[position[0], position[1], ("captured_at", "last tuesday")], &pano5);
    assert_eq!((status, error_code(&answer)), (400, "invalid_field"), "{answer}");
    assert!(answer["error"]["message"].as_str().unwrap().contains("RFC 3339"), "{answer}");
}

fn a_partial_panorama_upload_declares_its_coverage(store: StoreKind) {
    let Some(base) = BaseGallery::copy(store, "a_partial_panorama_upload_declares_its_coverage") else { return };
    let server = base.serve(&[], Some(ADMIN_TOKEN));
    let spec = common::openapi::Spec::load();
    // The left half of geovisio panorama 5, latitudes ±30°: 180° x 60°, 2880x960 (3:1).
    let path = &common::geovisio_panoramas()[4];
    let full = panoloc::encoder::preprocess::open_image(path, 1 << 30).unwrap();
    assert_eq!(full.dimensions(), (5760, 2880));
    let crop = image::imageops::crop_imm(&full, 0, 960, 2880, 960).to_image();
    let mut jpeg = Vec::new();
    crop.write_to(&mut std::io::Cursor::new(&mut jpeg), image::ImageFormat::Jpeg).unwrap();
    let post = |fields: &[(&str, &str)], query: &str| {
        let mut all = vec![("lat", "48.8583"), ("lon", "2.2945"), ("heading_deg", "100")];
        all.extend_from_slice(fields);
        let (ct, body) = multipart(&all, Some((&jpeg, "image/jpeg")));
        let (status, _, reply) =
            server.request("POST", &format!("/v1/admin/panoramas{query}"), Some(&ct), Some(ADMIN_TOKEN), &body);
        (status, serde_json::from_slice::<Value>(&reply).unwrap())
    };
    // Alone, out of range or not a number: refused before anything is stored.
    for fields in [
        vec![("h_coverage_deg", "180")],
        vec![("v_coverage_deg", "60")],
        vec![("h_coverage_deg", "400"), ("v_coverage_deg", "60")],
        vec![("h_coverage_deg", "180"), ("v_coverage_deg", "0")],
        vec![("h_coverage_deg", "180"), ("v_coverage_deg", "190")],
        vec![("h_coverage_deg", "NaN"), ("v_coverage_deg", "60")],
        vec![("h_coverage_deg", "half"), ("v_coverage_deg", "60")],
    ] {
        let (status, answer) = post(&fields, "");
        assert_eq!((status, error_code(&answer)), (400, "invalid_field"), "{fields:?}: {answer}");
        spec.validate_response("/v1/admin/panoramas", "post", 400, &answer);
    }
    // Narrower than one 60° window.
    let (status, answer) = post(&[("h_coverage_deg", "40"), ("v_coverage_deg", "60")], "");
    assert_eq!((status, error_code(&answer)), (400, "invalid_panorama"), "{answer}");
    assert_eq!(ids_by_file(&server).len(), 4, "a refused upload stores nothing");

    let (status, job) = post(&[("h_coverage_deg", "180"), ("v_coverage_deg", "60")], "?wait=true");
    assert_eq!(status, 200, "{job}");
    spec.validate_response("/v1/admin/panoramas", "post", 200, &job);
    assert_eq!(job["state"], "done", "{job}");
    let id = job["panorama_id"].as_i64().unwrap();
    let (status, p) = server.json(&format!("/v1/panoramas/{id}"));
    assert_eq!(status, 200);
    assert_eq!((p["width"].as_i64(), p["height"].as_i64()), (Some(2880), Some(960)));
    // At 22.5° strides, 180° holds six 60° windows in each of the two 60° banks (level and tilted),
    // seven 45° ones and five 90° ones (a full panorama has 16 a bank).
    assert_eq!(p["window_count"], 6 + 6 + 7 + 5, "{p}");

    // The crop's source panorama is in the gallery too, with the same pixels, and may win on them (a
    // 45° window of it did once the plan had banks): a GPS prior at the crop's place asks for it.
    let prior = [("top_n", "1"), ("lat", "48.8583"), ("lon", "2.2945"), ("radius_m", "10")];
    for yaw in [75.0, 110.0] {
        let (status, answer) = localize(&server, &rendered_view(path, yaw), &prior);
        assert_eq!(status, 200, "{answer}");
        let best = &answer["results"][0];
        assert_eq!(best["panorama_id"].as_i64(), Some(id), "a view at yaw {yaw}: {answer}");
        let b = &best["window"]["bbox"];
        let (x, w) = (b["x"].as_i64().unwrap(), b["width"].as_i64().unwrap());
        assert!(x + w <= 2880 && b["y"].as_i64().unwrap() + b["height"].as_i64().unwrap() <= 960, "{b}");
        // The heading is the bearing of the crop's centre column, yaw 90°.
        let heading = best["window"]["heading_deg"].as_f64().unwrap();
        let refined = best["yaw_deg"].as_f64().unwrap();
        assert!((heading - (100.0 + refined - 90.0).rem_euclid(360.0)).abs() < 1e-6, "{best}");
    }
}

#[test]
fn admin_routes_are_disabled_without_a_configured_token() {
    let (_dir, gallery) = base_gallery_copy();
    let server = Server::start(&gallery, &[], None);
    let (ct, body) = multipart(&[("lat", "1"), ("lon", "2")], Some((b"x", "image/jpeg")));
    let (status, _, reply) = server.request("POST", "/v1/admin/panoramas", Some(&ct), Some(ADMIN_TOKEN), &body);
    let reply: Value = serde_json::from_slice(&reply).unwrap();
    assert_eq!((status, error_code(&reply)), (403, "admin_disabled"));
}

#[test]
fn read_only_comes_from_1_yes_or_the_bare_flag_and_a_bad_value_is_refused() {
    let (_dir, gallery) = base_gallery_copy();
    // An unknown job: 404 where admin routes are on, 403 admin_disabled where the server is read-only.
    let admin = |server: &Server| {
        let (status, _, body) = server.request("GET", "/v1/admin/jobs/999999", None, Some(ADMIN_TOKEN), b"");
        let body: Value = serde_json::from_slice(&body).unwrap();
        (status, error_code(&body).to_string())
    };
    let read_only = (403, "admin_disabled".to_string());
    for value in ["1", "Yes"] {
        let server = Server::start_with_env(&gallery, &[], Some(ADMIN_TOKEN), &[("PANOLOC_READ_ONLY", value)]);
        assert_eq!(admin(&server), read_only, "PANOLOC_READ_ONLY={value}");
    }
    let server = Server::start(&gallery, &["--read-only"], Some(ADMIN_TOKEN));
    assert_eq!(admin(&server), read_only, "--read-only");
    drop(server);
    let server = Server::start_with_env(&gallery, &[], Some(ADMIN_TOKEN), &[("PANOLOC_READ_ONLY", "0")]);
    assert_eq!(admin(&server), (404, "not_found".to_string()), "PANOLOC_READ_ONLY=0");
    drop(server);

    let out = common::server::panoloc()
        .args(["serve", "--addr", "127.0.0.1:0", "--gallery"])
        .arg(&gallery)
        .env("PANOLOC_READ_ONLY", "maybe")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("'maybe'") && stderr.contains("1/0, true/false, yes/no"), "{stderr}");
}

fn a_kill_during_ingest_loses_no_acknowledged_upload(store: StoreKind) {
    let Some(base) = BaseGallery::copy(store, "a_kill_during_ingest_loses_no_acknowledged_upload") else { return };
    let server = base.serve(&[], Some(ADMIN_TOKEN));
    let panoramas = common::geovisio_panoramas();
    // Panorama 5 plus two re-encodings of panorama 1 (distinct bytes, so distinct uploads).
    let mut uploads = vec![std::fs::read(&panoramas[4]).unwrap()];
    for quality in [80, 70] {
        uploads.push(reencoded(&panoramas[0], quality));
    }
    let mut acknowledged = Vec::new();
    for (i, bytes) in uploads.iter().enumerate() {
        let lat = format!("{}", 10.0 + i as f64);
        let (ct, body) = multipart(&[("lat", &lat), ("lon", "20")], Some((bytes, "image/jpeg")));
        let (status, _, reply) = server.request("POST", "/v1/admin/panoramas", Some(&ct), Some(ADMIN_TOKEN), &body);
        assert_eq!(status, 202, "{}", String::from_utf8_lossy(&reply));
        let job: Value = serde_json::from_slice(&reply).unwrap();
        acknowledged.push(job["panorama_id"].as_i64().unwrap());
    }
    // Killed right after the last acknowledgement: at least the last upload is still being indexed.
    server.kill();

    let server = base.serve(&[], Some(ADMIN_TOKEN));
    let start = Instant::now();
    for id in &acknowledged {
        loop {
            let (status, p) = server.json(&format!("/v1/panoramas/{id}"));
            if status == 200 {
                assert_eq!(p["window_count"], 4 * 16, "four banks of 16");
                break;
            }
            assert!(start.elapsed() < Duration::from_secs(180), "panorama {id} never became searchable");
            std::thread::sleep(Duration::from_millis(200));
        }
    }
    drop(server);
    let problems = base.verify();
    assert!(problems.is_empty(), "verify: {problems:?}");
}

/// Whether the process has stopped itself (SIGSTOP: state `T` in /proc/PID/stat).
fn stopped(pid: u32) -> bool {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    stat.rfind(')').and_then(|i| stat[i + 1..].split_whitespace().next()) == Some("T")
}

/// DELETE lands while the worker encodes the upload: once it has answered `deleted: true`, the
/// panorama never becomes searchable, even when the server dies just after the worker's commit
/// would have landed (it stops itself there, `PANOLOC_STOP_AT_PHASE`, and is killed). Meanwhile a
/// re-post of the queued image with other fields is a 409 naming its job; with the same, a retry.
fn a_panorama_deleted_while_its_job_runs_never_becomes_searchable(store: StoreKind) {
    let test = "a_panorama_deleted_while_its_job_runs_never_becomes_searchable";
    let Some(base) = BaseGallery::copy(store, test) else { return };
    let logs = tempfile::tempdir().unwrap();
    let log = logs.path().join("serve.log");
    let env = [("PANOLOC_TRACE_PHASES", "1"), ("PANOLOC_STOP_AT_PHASE", "ingest.job_done")];
    let stderr = std::fs::File::create(&log).unwrap();
    let server = Server::start_at(base.gallery(), &[], Some(ADMIN_TOKEN), &env, stderr.into());
    let marks = |name: &str| {
        let text = std::fs::read_to_string(&log).unwrap_or_default();
        text.lines().filter(|l| l.strip_prefix("panoloc-phase ") == Some(name)).count()
    };
    let spec = common::openapi::Spec::load();
    let pano5 = std::fs::read(&common::geovisio_panoramas()[4]).unwrap();
    let (ct, body) = multipart(&[("lat", "48.8583"), ("lon", "2.2945")], Some((&pano5, "image/jpeg")));
    let idle = marks("ingest.idle");
    let (status, _, reply) = server.request("POST", "/v1/admin/panoramas", Some(&ct), Some(ADMIN_TOKEN), &body);
    let job: Value = serde_json::from_slice(&reply).unwrap();
    assert_eq!(status, 202, "{job}");
    let (job_id, panorama_id) = (job["job_id"].as_i64().unwrap(), job["panorama_id"].as_i64().unwrap());
    // Encoding a 5760x2880 panorama's 64 windows takes seconds: the requests below land inside it.
    eventually(Duration::from_secs(60), "the worker encodes the upload", || marks("ingest.encode") == 1);

    let (status, _, reply) = server.request("POST", "/v1/admin/panoramas", Some(&ct), Some(ADMIN_TOKEN), &body);
    let again: Value = serde_json::from_slice(&reply).unwrap();
    assert_eq!((status, again["job_id"].as_i64()), (202, Some(job_id)), "the same fields are a retry: {again}");
    let (moved_ct, moved) = multipart(&[("lat", "10"), ("lon", "20")], Some((&pano5, "image/jpeg")));
    let (status, _, reply) = server.request("POST", "/v1/admin/panoramas", Some(&moved_ct), Some(ADMIN_TOKEN), &moved);
    let conflict: Value = serde_json::from_slice(&reply).unwrap();
    assert_eq!((status, error_code(&conflict)), (409, "conflict"), "other fields are not dropped silently: {conflict}");
    assert!(conflict["error"]["message"].as_str().unwrap().contains(&format!("job {job_id} ")), "{conflict}");
    spec.validate_response("/v1/admin/panoramas", "post", 409, &conflict);

    let delete = format!("/v1/admin/panoramas/{panorama_id}");
    let (status, _, reply) = server.request("DELETE", &delete, None, Some(ADMIN_TOKEN), b"");
    let deleted: Value = serde_json::from_slice(&reply).unwrap();
    assert_eq!((status, deleted["deleted"].as_bool()), (200, Some(true)), "{deleted}");
    assert_eq!(marks("ingest.job_done"), 0, "the DELETE landed while the job was running");
    // The worker ends the job: refused at its commit (idle again), or committed and stopped there.
    let pid = server.child.id();
    eventually(Duration::from_secs(120), "the worker ends the job", || stopped(pid) || marks("ingest.idle") > idle);
    server.kill();

    let server = base.serve(&[], Some(ADMIN_TOKEN));
    let (status, found) = server.json(&format!("/v1/panoramas/{panorama_id}"));
    assert_eq!(status, 404, "a panorama deleted with `deleted: true` came back after a crash: {found}");
    assert_eq!(server.json("/readyz").1["panoramas"], 4);
    let (status, _, reply) = server.request("GET", &format!("/v1/admin/jobs/{job_id}"), None, Some(ADMIN_TOKEN), b"");
    let job: Value = serde_json::from_slice(&reply).unwrap();
    assert_eq!((status, job["state"].as_str()), (200, Some("cancelled")), "{job}");
    drop(server);
    let problems = base.verify();
    assert!(problems.is_empty(), "verify: {problems:?}");
}

/// Sends `head` and then a body of `body_len` bytes (from another thread) while it reads the
/// answer: the status, the JSON body, and whether the whole body went out (a reset breaks it).
fn answer_while_sending(server: &Server, head: &str, body_len: usize) -> (u16, Value, std::io::Result<()>) {
    use std::io::{Read, Write};
    let mut stream = std::net::TcpStream::connect(server.base.strip_prefix("http://").unwrap()).unwrap();
    stream.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    stream.write_all(format!("{head}content-length: {body_len}\r\n\r\n").as_bytes()).unwrap();
    let mut writer = stream.try_clone().unwrap();
    let sender = std::thread::spawn(move || -> std::io::Result<()> {
        let chunk = vec![0x5Au8; 64 << 10];
        let mut left = body_len;
        while left > 0 {
            let n = left.min(chunk.len());
            writer.write_all(&chunk[..n])?;
            left -= n;
        }
        Ok(())
    });
    let (mut answer, mut buf) = (Vec::new(), [0u8; 8192]);
    let (head_end, length) = loop {
        if let Some(end) = answer.windows(4).position(|w| w == b"\r\n\r\n") {
            let head = String::from_utf8_lossy(&answer[..end]).to_ascii_lowercase();
            let length =
                head.lines().find_map(|l| l.strip_prefix("content-length:")).map(|v| v.trim().parse().unwrap());
            if answer.len() >= end + 4 + length.unwrap_or(0) {
                break (end + 4, length.unwrap_or(0));
            }
        }
        let n = stream.read(&mut buf).unwrap_or_else(|e| panic!("reading the answer to {head:?}: {e}"));
        assert!(n > 0, "closed before the answer to {head:?}: {:?}", String::from_utf8_lossy(&answer));
        answer.extend_from_slice(&buf[..n]);
    };
    let status = String::from_utf8_lossy(&answer[9..12]).parse().unwrap();
    let body = serde_json::from_slice(&answer[head_end..head_end + length]).unwrap_or(Value::Null);
    (status, body, sender.join().unwrap())
}

#[test]
fn bad_requests_get_clean_errors_and_the_server_keeps_serving() {
    let (_dir, gallery) = base_gallery_copy();
    // One place in the encode pool, so a held upload makes the next one a 503.
    let server = Server::start(
        &gallery,
        // No heavy lane: the 6000 x 6000 PNG below must take the encode pool's one place.
        &["--max-query-mb", "1", "--queue-depth", "0", "--encode-workers", "1", "--heavy-photo-mb", "1024"],
        Some(ADMIN_TOKEN),
    );
    let spec = common::openapi::Spec::load();

    // An early error reaches a client still sending a large body (15 MiB: more than the socket
    // buffers hold, under the drain's 16 MiB): it reads the answer, and its body goes out whole.
    let admin = |auth: &str, ct: &str| {
        format!(
            "POST /v1/admin/panoramas HTTP/1.1\r\nhost: x\r\nauthorization: Bearer {auth}\r\ncontent-type: {ct}\r\n"
        )
    };
    let big = 15 << 20;
    let early = |what: &str, head: &str, want: (u16, &str)| {
        let (status, body, sent) = answer_while_sending(&server, head, big);
        assert_eq!((status, body["error"]["code"].as_str().unwrap_or_default()), want, "{what}: {body}");
        assert!(sent.is_ok(), "{what}: the client was cut off while sending: {sent:?}");
    };
    early("a wrong token", &admin("wrong", "image/jpeg"), (401, "unauthorized"));
    early(
        "a declared length over the limit",
        "POST /v1/localize HTTP/1.1\r\nhost: x\r\ncontent-type: image/jpeg\r\n",
        (413, "payload_too_large"),
    );
    early("a text body", &admin(ADMIN_TOKEN, "text/plain"), (415, "unsupported_media_type"));
    {
        // A photo that has arrived holds the only place while it decodes (a body still arriving
        // holds none): a flat 6000 x 6000 PNG, small to send and long to decode. Once the pool's
        // gauge shows it taken, an upload is refused before its body is read.
        let mut slow = Vec::new();
        image::RgbImage::from_pixel(6000, 6000, image::Rgb([90, 120, 150]))
            .write_to(&mut std::io::Cursor::new(&mut slow), image::ImageFormat::Png)
            .unwrap();
        assert!(slow.len() < 1 << 20, "{} B", slow.len());
        let mut refused = None;
        for _ in 0..5 {
            let holder = {
                let (base, slow) = (server.base.clone(), slow.clone());
                std::thread::spawn(move || {
                    ureq::post(&format!("{base}/v1/localize")).header("content-type", "image/png").send(&slow[..]).ok();
                })
            };
            let taken = || {
                let metrics = server.get("/metrics").unwrap().2;
                String::from_utf8_lossy(&metrics).lines().any(|l| l == "panoloc_encode_queue_depth 1")
            };
            let start = std::time::Instant::now();
            while !taken() && start.elapsed() < Duration::from_secs(10) {
                std::thread::sleep(Duration::from_millis(2));
            }
            let (status, body, sent) = answer_while_sending(&server, &admin(ADMIN_TOKEN, "image/jpeg"), big);
            holder.join().unwrap();
            if status == 503 {
                refused = Some((body, sent));
                break;
            }
        }
        // Five tries, each with the place seen taken first: the decode outlasting a request head is all it needs.
        let (body, sent) = refused.expect("no try was refused while the only place was taken");
        assert_eq!(body["error"]["code"], "overloaded", "{body}");
        assert!(sent.is_ok(), "no place in the encode pool: the client was cut off while sending: {sent:?}");
    }

    let good = rendered_view(&common::geovisio_panoramas()[0], 30.0);
    let mut huge_png = Vec::new();
    {
        // A valid PNG header declaring 30000 x 30000 pixels.
        huge_png.extend_from_slice(b"\x89PNG\r\n\x1a\n");
        let mut ihdr = Vec::new();
        ihdr.extend_from_slice(b"IHDR");
        ihdr.extend_from_slice(&30000u32.to_be_bytes());
        ihdr.extend_from_slice(&30000u32.to_be_bytes());
        ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
        huge_png.extend_from_slice(&13u32.to_be_bytes());
        huge_png.extend_from_slice(&ihdr);
        huge_png.extend_from_slice(&crc32(&ihdr).to_be_bytes());
        // The start of the pixel data (a decompression bomb would go on for gigabytes).
        let idat = b"IDAT\x78\x9c\x01\x00\x00";
        huge_png.extend_from_slice(&5u32.to_be_bytes());
        huge_png.extend_from_slice(idat);
        huge_png.extend_from_slice(&crc32(idat).to_be_bytes());
    }
    let cases: Vec<(&str, Vec<u8>, &str, u16, &str)> = vec![
        ("empty", Vec::new(), "image/jpeg", 400, "invalid_image"),
        ("truncated", good[..good.len() / 3].to_vec(), "image/jpeg", 400, "invalid_image"),
        ("not an image", b"hello, I am text".to_vec(), "image/jpeg", 400, "invalid_image"),
        ("30k x 30k PNG header", huge_png, "image/png", 413, "image_too_large"),
        ("too many bytes", vec![0xFF; 2 << 20], "image/jpeg", 413, "payload_too_large"),
        ("wrong content type", good.clone(), "text/plain", 415, "unsupported_media_type"),
    ];
    for (name, bytes, ct, want_status, want_code) in &cases {
        // Both as a raw body and as a multipart part (except the content-type case).
        let (status, _, body) = server.request("POST", "/v1/localize", Some(ct), None, bytes);
        let body: Value = serde_json::from_slice(&body).unwrap_or_else(|_| panic!("{name}: not JSON"));
        assert_eq!(status, *want_status, "{name} (raw): {body}");
        assert_eq!(error_code(&body), *want_code, "{name} (raw): {body}");
        spec.validate_response("/v1/localize", "post", status, &body);
        if *ct != "text/plain" {
            let (mct, mbody) = multipart(&[], Some((bytes, ct)));
            let (status, _, body) = server.request("POST", "/v1/localize", Some(&mct), None, &mbody);
            let body: Value = serde_json::from_slice(&body).unwrap();
            assert_eq!(status, *want_status, "{name} (multipart): {body}");
            assert_eq!(error_code(&body), *want_code, "{name} (multipart): {body}");
        }
    }
    for (fields, code) in [
        (vec![("top_n", "0")], "invalid_field"),
        (vec![("top_n", "51")], "invalid_field"),
        (vec![("top_n", "many")], "invalid_field"),
        (vec![("lat", "10")], "invalid_field"),
        (vec![("lat", "100"), ("lon", "0"), ("radius_m", "5")], "invalid_field"),
        // 10,000 km would score every panorama window by window: no prior, refused.
        (vec![("lat", "45"), ("lon", "4"), ("radius_m", "1e7")], "invalid_field"),
    ] {
        let (status, body) = localize(&server, &good, &fields);
        assert_eq!((status, error_code(&body)), (400, code), "{fields:?}: {body}");
    }
    let (ct, body) = multipart(&[("top_n", "2")], None);
    let (status, _, body) = server.request("POST", "/v1/localize", Some(&ct), None, &body);
    let body: Value = serde_json::from_slice(&body).unwrap();
    assert_eq!((status, error_code(&body)), (400, "missing_image"));
    let (status, _, body) =
        server.request("POST", "/v1/localize", Some("multipart/form-data; boundary=x"), None, b"garbage");
    let body: Value = serde_json::from_slice(&body).unwrap();
    assert_eq!(status, 400, "{body}");

    // Still serving.
    let (status, answer) = localize(&server, &good, &[]);
    assert_eq!(status, 200, "{answer}");
    assert_eq!(server.json("/healthz").0, 200);
}

#[test]
fn a_file_under_another_name_than_image_is_named_in_the_error() {
    let (_dir, gallery) = base_gallery_copy();
    let server = Server::start(&gallery, &[], None);
    let photo = rendered_view(&common::geovisio_panoramas()[0], 30.0);
    let photo = photo.as_slice();
    let post = |parts: &[Part]| {
        let (ct, body) = multipart_parts(parts);
        let (status, _, body) = server.request("POST", "/v1/localize", Some(&ct), None, &body);
        (status, serde_json::from_slice::<Value>(&body).unwrap())
    };
    let top_n: Part = ("top_n", None, None, &b"2"[..]);
    // A file part (a filename, an image content type, or both) under another name.
    for (filename, content_type) in
        [(Some("IMG_0001.jpg"), Some("image/jpeg")), (None, Some("image/jpeg")), (Some("p.jpg"), None)]
    {
        let (status, body) = post(&[top_n, ("photo", filename, content_type, photo)]);
        assert_eq!((status, error_code(&body)), (400, "missing_image"), "{filename:?} {content_type:?}: {body}");
        assert_eq!(
            body["error"]["message"], "expected a file field named `image` (got `photo`)",
            "{filename:?} {content_type:?}"
        );
    }
    // Even when its bytes happen to be text.
    let (status, body) = post(&[("upload", Some("notes.txt"), Some("text/plain"), &b"hello"[..])]);
    assert_eq!((status, error_code(&body)), (400, "missing_image"), "{body}");
    assert_eq!(body["error"]["message"], "expected a file field named `image` (got `upload`)");
    // A stray file beside the `image` part does no harm.
    let (status, body) = post(&[
        ("photo", Some("a.jpg"), Some("image/jpeg"), photo),
        ("image", Some("b.jpg"), Some("image/jpeg"), photo),
    ]);
    assert_eq!(status, 200, "{body}");
    // Without a filename or an image type, bytes that are not text are still a bad text field.
    let (status, body) =
        post(&[("image", Some("b.jpg"), Some("image/jpeg"), photo), ("note", None, None, &b"\xff\xfe"[..])]);
    assert_eq!((status, error_code(&body)), (400, "invalid_field"), "{body}");
}

/// `jpeg` re-encoded as lossless WebP, stored turned by 90° with an EXIF orientation (6: rotate
/// 90° clockwise to display) that puts it upright again, as Android cameras write them.
fn sideways_webp(jpeg: &[u8]) -> Vec<u8> {
    use image::ImageEncoder;
    let upright = image::load_from_memory(jpeg).unwrap().to_rgb8();
    let stored = image::imageops::rotate270(&upright);
    // A little-endian TIFF with one IFD entry: Orientation (0x0112), SHORT, 1, value 6.
    let mut exif = b"II*\0\x08\0\0\0\x01\0\x12\x01\x03\0\x01\0\0\0\x06\0\0\0".to_vec();
    exif.extend_from_slice(&[0; 4]);
    let mut out = Vec::new();
    let mut encoder = image::codecs::webp::WebPEncoder::new_lossless(&mut out);
    encoder.set_exif_metadata(exif).unwrap();
    encoder.write_image(stored.as_raw(), stored.width(), stored.height(), image::ExtendedColorType::Rgb8).unwrap();
    out
}

#[test]
fn phone_formats_webp_is_localized_upright_and_heic_is_refused_with_what_to_do() {
    let (_dir, gallery) = base_gallery_copy();
    let server = Server::start(&gallery, &[], None);
    let ids = ids_by_file(&server);
    let panoramas = common::geovisio_panoramas();
    let jpeg = rendered_view(&panoramas[1], 200.0);
    let (_, as_jpeg) = localize(&server, &jpeg, &[("top_n", "1")]);
    let webp = sideways_webp(&jpeg);
    assert!(webp.starts_with(b"RIFF") && &webp[8..12] == b"WEBP");
    let post = |content_type: &str, body: &[u8], path: &str| {
        let (status, _, body) = server.request("POST", path, Some(content_type), None, body);
        (status, serde_json::from_slice::<Value>(&body).unwrap())
    };
    // Multipart and a raw image/webp body alike; upright (from the EXIF orientation), it finds
    // the panorama and the yaw the JPEG finds.
    let (ct, form) = multipart_parts(&[("image", Some("PXL_0001.webp"), Some("image/webp"), &webp)]);
    for (status, answer) in [post(&ct, &form, "/v1/localize"), post("image/webp", &webp, "/v1/localize?top_n=1")] {
        assert_eq!(status, 200, "{answer}");
        let (top, jpeg_top) = (&answer["results"][0], &as_jpeg["results"][0]);
        assert_eq!(top["panorama_id"].as_i64(), Some(ids[1]), "{answer}");
        let err = (top["yaw_deg"].as_f64().unwrap() - jpeg_top["yaw_deg"].as_f64().unwrap()).rem_euclid(360.0);
        assert!(err.min(360.0 - err) < 5.0, "webp {top} vs jpeg {jpeg_top}");
    }
    // HEIC: recognised by its ftyp brand or its declared type, refused with what to do.
    let heic = b"\0\0\0\x18ftypheic\0\0\0\0mif1heic\0\0\0\0meta";
    let (ct, form) = multipart_parts(&[("image", Some("IMG_0001.HEIC"), Some("image/heic"), &heic[..])]);
    for (status, answer) in [post(&ct, &form, "/v1/localize"), post("image/heic", &heic[..], "/v1/localize")] {
        assert_eq!((status, error_code(&answer)), (415, "unsupported_media_type"), "{answer}");
        let message = answer["error"]["message"].as_str().unwrap();
        assert!(message.contains("HEIC") && message.contains("JPEG") && message.contains("heif-convert"), "{message}");
    }
}

#[test]
fn overload_answers_503_with_retry_after_at_once() {
    let (_dir, gallery) = base_gallery_copy();
    let server = std::sync::Arc::new(Server::start(&gallery, &["--queue-depth", "0", "--encode-workers", "1"], None));
    let photo = std::sync::Arc::new(rendered_view(&common::geovisio_panoramas()[1], 10.0));
    let threads: Vec<_> = (0..8)
        .map(|_| {
            let (server, photo) = (server.clone(), photo.clone());
            std::thread::spawn(move || {
                let (ct, body) = multipart(&[], Some((&photo, "image/jpeg")));
                let (status, headers, _) = server.request("POST", "/v1/localize", Some(&ct), None, &body);
                (status, headers.get("retry-after").is_some())
            })
        })
        .collect();
    let outcomes: Vec<(u16, bool)> = threads.into_iter().map(|t| t.join().unwrap()).collect();
    assert!(outcomes.iter().all(|&(s, _)| s == 200 || s == 503), "{outcomes:?}");
    assert!(outcomes.iter().any(|&(s, _)| s == 200), "{outcomes:?}");
    assert!(outcomes.iter().any(|&(s, r)| s == 503 && r), "no request was refused: {outcomes:?}");
}

#[test]
fn openapi_documents_exactly_the_served_routes_and_its_examples_validate() {
    let spec = common::openapi::Spec::load();
    let mut documented = spec.operations();
    documented.sort();
    let mut served: Vec<(String, String)> =
        panoloc::api::routes().iter().map(|(m, p)| (m.to_ascii_lowercase(), p.to_string())).collect();
    served.sort();
    assert_eq!(documented, served);
    let checked = spec.validate_examples();
    assert!(checked >= 10, "only {checked} examples");
}

/// A served job as the spec's example has it; each mutation below breaks one rule of its schema.
fn valid_job() -> Value {
    serde_json::json!({"job_id": 1, "panorama_id": 6, "state": "queued", "error": null,
        "image_sha256": "9f2c5b1e0d8a7c6b5a4f3e2d1c0b9a8f7e6d5c4b3a2f1e0d9c8b7a6f5e4d3c2b",
        "job_url": "/v1/admin/jobs/1", "panorama_url": "/v1/panoramas/6",
        "created_at": "2026-12-13T19:00:00.000Z", "updated_at": "2026-12-13T19:00:00.000Z"})
}

#[test]
fn the_openapi_validator_rejects_a_response_that_breaks_its_schema() {
    use serde_json::json;
    let spec = common::openapi::Spec::load();
    let check = |v: &Value| spec.check_response("/v1/admin/panoramas", "post", 202, v);
    assert_eq!(check(&valid_job()), Ok(()));
    type Mutation = fn(&mut serde_json::Map<String, Value>);
    let mutations: [(&str, Mutation); 8] = [
        ("a missing required field", |j| {
            j.remove("state");
        }),
        ("an unknown field", |j| {
            j.insert("extra".into(), json!(1));
        }),
        ("a state outside the enum", |j| {
            j.insert("state".into(), json!("running"));
        }),
        ("a digest of the wrong length", |j| {
            j.insert("image_sha256".into(), json!("9f2c"));
        }),
        ("an upper-case digest", |j| {
            let upper = j["image_sha256"].as_str().unwrap().to_uppercase();
            j.insert("image_sha256".into(), json!(upper));
        }),
        ("a string for an integer", |j| {
            j.insert("job_id".into(), json!("1"));
        }),
        ("a float for an integer", |j| {
            j.insert("panorama_id".into(), json!(6.0));
        }),
        ("null where null is not allowed", |j| {
            j.insert("job_url".into(), Value::Null);
        }),
    ];
    for (what, mutate) in mutations {
        let mut bad = valid_job();
        mutate(bad.as_object_mut().unwrap());
        assert!(check(&bad).is_err(), "{what} passed: {bad}");
    }

    // Through a response $ref (BadRequest), into nested objects, and bounds.
    let error = json!({"error": {"code": "invalid_image", "message": "decoding image"}});
    assert_eq!(spec.check_response("/v1/localize", "post", 400, &error), Ok(()));
    let nested = json!({"error": {"code": "invalid_image"}});
    assert!(spec.check_response("/v1/localize", "post", 400, &nested).is_err());
    let window = json!({"index": 0, "yaw_deg": 10.0, "fov_deg": 60.0, "pitch_deg": 0.0, "heading_deg": null,
                        "bbox": {"x": 0, "y": 0, "width": 10, "height": 10}});
    assert_eq!(spec.check("/components/schemas/Window", &window), Ok(()));
    let mut far = window.clone();
    far["yaw_deg"] = json!(361.0);
    assert!(spec.check("/components/schemas/Window", &far).is_err());
    let mut empty = window;
    empty["bbox"]["width"] = json!(0);
    assert!(spec.check("/components/schemas/Window", &empty).is_err());
}

/// A panorama file decoded and encoded again: the same picture, different bytes (a new upload).
fn reencoded(path: &std::path::Path, quality: u8) -> Vec<u8> {
    let image = panoloc::encoder::preprocess::open_image(path, 1 << 30).unwrap();
    let mut bytes = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, quality).encode_image(&image).unwrap();
    bytes
}

/// CRC-32 (IEEE) for the hand-made PNG chunk.
fn crc32(data: &[u8]) -> u32 {
    let mut crc = 0xFFFF_FFFFu32;
    for &b in data {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 != 0 { (crc >> 1) ^ 0xEDB8_8320 } else { crc >> 1 };
        }
    }
    !crc
}

/// `serve --read-only` beside a writer on the same gallery directory serves what the writer
/// commits (here a delete) within its `--follow-ms`; with `--follow-ms 0` it keeps its start view.
#[test]
fn a_read_only_server_follows_the_writer_on_the_same_gallery() {
    let (_dir, gallery) = base_gallery_copy();
    let writer = Server::start(&gallery, &[], Some(ADMIN_TOKEN));
    let follower = Server::start(&gallery, &["--read-only", "--follow-ms", "100"], None);
    let frozen = Server::start(&gallery, &["--read-only", "--follow-ms", "0"], None);
    let ids = ids_by_file(&writer);
    assert_eq!((ids.len(), ids_by_file(&follower), ids_by_file(&frozen)), (4, ids.clone(), ids.clone()));

    let victim = ids[1];
    let (status, _, reply) =
        writer.request("DELETE", &format!("/v1/admin/panoramas/{victim}"), None, Some(ADMIN_TOKEN), b"");
    assert_eq!(status, 200, "{}", String::from_utf8_lossy(&reply));
    let start = Instant::now();
    while ids_by_file(&follower).contains(&victim) {
        assert!(start.elapsed() < Duration::from_secs(20), "the follower still serves panorama {victim}");
        std::thread::sleep(Duration::from_millis(50));
    }
    assert_eq!(follower.json(&format!("/v1/panoramas/{victim}")).0, 404);
    assert_eq!(ids_by_file(&follower), ids_by_file(&writer));
    assert_eq!(ids_by_file(&frozen), ids, "--follow-ms 0 serves the gallery as it was at start");
}
