//! A disk that fills during ingest loses no acknowledged upload.
//!
//! The real server runs on a gallery inside a small tmpfs, and the test fills that filesystem with
//! a ballast file to the byte it wants, so the failures land where they hurt: an upload that does
//! not fit (a clean 507), a panorama whose catalog commit fails after its upload was acknowledged,
//! and then a commit that fits while the seal after it does not. At each step the server's view
//! must equal the catalog on disk; once space is back the queued job is indexed, and after a
//! kill -9 every acknowledged panorama is still there.
//!
//! Mounting needs a mount namespace of its own: the test re-runs itself under `unshare`, so the
//! tmpfs disappears with it, whatever happens.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use common::server::{ADMIN_TOKEN, Server, base_gallery_copy, multipart, panoloc};
use panoloc::gallery::{Access, Gallery};

const INSIDE: &str = "PANOLOC_TEST_PRIVATE_MOUNTS";
const TEST: &str = "a_full_disk_during_ingest_loses_no_acknowledged_upload";

#[test]
fn a_full_disk_during_ingest_loses_no_acknowledged_upload() {
    if std::env::var_os(INSIDE).is_some() {
        full_disk_scenario();
        return;
    }
    let mut unshare = Command::new("unshare");
    if !is_root() {
        unshare.args(["--user", "--map-root-user"]);
    }
    let status = unshare
        .args(["--mount", "--propagation", "private"])
        .arg(std::env::current_exe().unwrap())
        .args(["--exact", TEST, "--nocapture", "--test-threads", "1"])
        .env(INSIDE, "1")
        .status()
        .expect("running the test under unshare (util-linux) for a private tmpfs");
    assert!(status.success(), "the full-disk scenario failed (its output is above)");
}

fn is_root() -> bool {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status.lines().any(|l| l.starts_with("Uid:") && l.split_whitespace().nth(1) == Some("0"))
}

/// A tmpfs of `bytes` at `dir`, unmounted on drop.
struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(dir: &Path, bytes: u64) -> Self {
        std::fs::create_dir_all(dir).unwrap();
        let status = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={bytes}"), "tmpfs"])
            .arg(dir)
            .status()
            .unwrap();
        assert!(status.success(), "mounting a tmpfs at {}", dir.display());
        Self(dir.to_path_buf())
    }

    fn free_bytes(&self) -> u64 {
        let out = Command::new("stat").args(["-f", "-c", "%a %S"]).arg(&self.0).output().unwrap();
        let text = String::from_utf8(out.stdout).unwrap();
        let mut parts = text.split_whitespace().map(|v| v.parse::<u64>().unwrap());
        parts.next().unwrap() * parts.next().unwrap()
    }

    /// Sizes the ballast file so that about `free` bytes stay free.
    fn leave_free(&self, free: u64) {
        let ballast = self.0.join("ballast");
        let current = std::fs::metadata(&ballast).map(|m| m.len()).unwrap_or(0);
        let target = (current + self.free_bytes()).saturating_sub(free);
        if target < current {
            std::fs::OpenOptions::new().write(true).open(&ballast).unwrap().set_len(target).unwrap();
        } else {
            // Real bytes: tmpfs does not count a sparse file's holes.
            use std::io::Write;
            let mut file = std::fs::OpenOptions::new().create(true).append(true).open(&ballast).unwrap();
            let chunk = vec![0xA5u8; 1 << 16];
            let mut left = target - current;
            while left > 0 {
                let n = left.min(chunk.len() as u64) as usize;
                if file.write_all(&chunk[..n]).is_err() {
                    break;
                }
                left -= n as u64;
            }
        }
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

/// Distinct 2:1 panoramas (JPEG) made from geovisio's fifth, which the base gallery lacks.
fn panoramas() -> Vec<Vec<u8>> {
    let source = panoloc::encoder::preprocess::open_image(&common::geovisio("5.jpg"), 1 << 30).unwrap();
    let small = image::imageops::resize(&source, 2048, 1024, image::imageops::FilterType::Triangle);
    let variants = [
        small.clone(),
        image::imageops::flip_horizontal(&small),
        image::imageops::rotate180(&small),
        image::imageops::flip_vertical(&small),
    ];
    variants
        .iter()
        .map(|v| {
            let mut out = std::io::Cursor::new(Vec::new());
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 85).encode_image(v).unwrap();
            out.into_inner()
        })
        .collect()
}

fn upload(server: &Server, image: &[u8], wait: bool, n: usize) -> (u16, ureq::http::HeaderMap, serde_json::Value) {
    let lat = format!("{}", 48.0 + n as f64 * 1e-3);
    let (ct, body) = multipart(&[("lat", &lat), ("lon", "2.0")], Some((image, "image/jpeg")));
    let path = if wait { "/v1/admin/panoramas?wait=true" } else { "/v1/admin/panoramas" };
    let (status, headers, body) = server.request("POST", path, Some(&ct), Some(ADMIN_TOKEN), &body);
    let json = serde_json::from_slice(&body).unwrap_or(serde_json::Value::Null);
    (status, headers, json)
}

fn job_state(server: &Server, job: i64) -> String {
    let (status, _, body) = server.request("GET", &format!("/v1/admin/jobs/{job}"), None, Some(ADMIN_TOKEN), &[]);
    assert_eq!(status, 200);
    let json: serde_json::Value = serde_json::from_slice(&body).unwrap();
    json["state"].as_str().unwrap().to_string()
}

fn served_panoramas(server: &Server) -> u64 {
    server.json("/readyz").1["panoramas"].as_u64().unwrap()
}

/// What a fresh reader of the catalog on disk sees.
fn panoramas_on_disk(gallery: &Path) -> usize {
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    runtime.block_on(async {
        let reader = Gallery::open(gallery, Access::ReadOnly, None).await.unwrap();
        reader.snapshot().panorama_count()
    })
}

fn part_files(gallery: &Path) -> Vec<String> {
    let mut found = Vec::new();
    for sub in ["segments", "images"] {
        for entry in walk(&gallery.join(sub)) {
            if entry.to_string_lossy().ends_with(".part") {
                found.push(entry.display().to_string());
            }
        }
    }
    found
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let path = entry.path();
        out.push(path.clone());
        if path.is_dir() {
            out.extend(walk(&path));
        }
    }
    out
}

/// CPU seconds the process used so far (user + system).
fn cpu_seconds(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    let after_name = &stat[stat.rfind(')').unwrap() + 2..];
    let fields: Vec<&str> = after_name.split_whitespace().collect();
    // utime and stime are fields 14 and 15 of stat(5), i.e. 11 and 12 after the name and state.
    let ticks: f64 = fields[11].parse::<f64>().unwrap() + fields[12].parse::<f64>().unwrap();
    ticks / 100.0
}

fn wait_until(what: &str, timeout: Duration, mut done: impl FnMut() -> bool) {
    let start = Instant::now();
    while !done() {
        assert!(start.elapsed() < timeout, "{what}: not within {timeout:?}");
        std::thread::sleep(Duration::from_millis(200));
    }
}

fn full_disk_scenario() {
    let (_base, base_gallery) = base_gallery_copy();
    let images = panoramas();
    let root = tempfile::tempdir().unwrap();
    let gallery_bytes: u64 =
        walk(&base_gallery).iter().filter_map(|p| std::fs::metadata(p).ok()).map(|m| m.len()).sum();
    // Room for the gallery twice over once the filler is gone: a seal rewrites the head's windows
    // into a segment and a graph (four banks of 12,288-d rows).
    let fs = Tmpfs::mount(&root.path().join("fs"), 2 * gallery_bytes + (24 << 20));
    let gallery = fs.0.join("gallery");
    let status = Command::new("cp").arg("-a").arg(&base_gallery).arg(&gallery).status().unwrap();
    assert!(status.success());
    // Every add seals, so a full disk also meets segment and graph writes.
    let server = Server::start(&gallery, &["--seal-threshold", "16"], Some(ADMIN_TOKEN));
    assert_eq!(served_panoramas(&server), 4);

    // 1. No room for the image: a clean 507 with Retry-After, and nothing is stored.
    fs.leave_free(0);
    let (status, headers, body) = upload(&server, &images[2], false, 2);
    assert_eq!((status, body["error"]["code"].as_str()), (507, Some("insufficient_storage")), "{body}");
    let retry_after = headers.get("retry-after").and_then(|v| v.to_str().ok()).and_then(|v| v.parse::<u64>().ok());
    assert!(retry_after.is_some_and(|s| s > 0), "a 507 says when to retry: {headers:?}");
    assert_eq!(served_panoramas(&server) as usize, panoramas_on_disk(&gallery));

    // 2. Acknowledged, then the disk fills before the worker has encoded the panorama, so its catalog
    // commit fails. The job stays queued (not failed) and memory stays equal to disk. (Filling it
    // right after the 202, rather than leaving a few KiB, is what makes the failure certain: a
    // transaction that failed earlier leaves WAL pages that a later one can reuse without new space.)
    fs.leave_free(images[0].len() as u64 + (256 << 10));
    let (status, _, body) = upload(&server, &images[0], false, 0);
    fs.leave_free(0);
    assert_eq!(status, 202, "{body}");
    let job = body["job_id"].as_i64().unwrap();
    // The worker encodes the panorama once (seconds of CPU with the default DINOv2), then meets
    // the full disk; measure once the encoding is over (a second with under 0.3 CPU s), so what is
    // measured is the waiting. A worker that re-encodes or spins never gets there.
    wait_until("the worker's encoding ends", Duration::from_secs(120), || {
        let before = cpu_seconds(server.child.id());
        std::thread::sleep(Duration::from_secs(1));
        cpu_seconds(server.child.id()) - before < 0.3
    });
    let cpu_before = cpu_seconds(server.child.id());
    std::thread::sleep(Duration::from_secs(4));
    let cpu_used = cpu_seconds(server.child.id()) - cpu_before;
    assert_eq!(job_state(&server, job), "queued", "a full disk is not a failed job");
    assert_eq!(served_panoramas(&server), 4, "the failed commit is not served from memory");
    assert_eq!(panoramas_on_disk(&gallery), 4);
    assert!(cpu_used < 1.5, "the worker waits for space instead of spinning: {cpu_used:.2} CPU s in 4 s");
    assert!(part_files(&gallery).is_empty(), "{:?}", part_files(&gallery));
    println!("while full: {cpu_used:.2} CPU s in 4 s");

    // 3. Room for the commit (the panorama's local features, 16 KiB a window, and its head rows
    // inline in the catalog, written twice through the WAL), not for a seal on top: the panorama
    // is added and its job done, and no segment leftovers hold the space.
    let encoder = common::default_encoder_config();
    let windows = common::default_gallery_config(&encoder).windows.plan(2048, 1024).unwrap().len() as u64;
    let head_bytes = windows * encoder.dim() as u64 * 4;
    fs.leave_free(windows * (16 << 10) + 3 * head_bytes);
    wait_until("the queued job is indexed once space is back", Duration::from_secs(180), || {
        job_state(&server, job) != "queued"
    });
    assert_eq!(job_state(&server, job), "done");
    assert_eq!(served_panoramas(&server), 5);
    assert_eq!(panoramas_on_disk(&gallery), 5);
    assert!(part_files(&gallery).is_empty(), "{:?}", part_files(&gallery));

    // 4. Space is back: an upload with wait=true is indexed (and sealed) at once.
    std::fs::remove_file(fs.0.join("ballast")).unwrap();
    let (status, _, body) = upload(&server, &images[1], true, 1);
    assert_eq!(status, 200, "{body}");
    assert_eq!(body["state"], "done");
    let second = body["panorama_id"].as_i64().unwrap();
    assert_eq!(served_panoramas(&server), 6);

    // 5. kill -9: every acknowledged panorama is there after a restart, and the gallery verifies.
    server.kill();
    let verify = panoloc().args(["gallery", "verify", "--gallery"]).arg(&gallery).output().unwrap();
    assert!(verify.status.success(), "{}", String::from_utf8_lossy(&verify.stdout));
    let server = Server::start(&gallery, &[], Some(ADMIN_TOKEN));
    assert_eq!(served_panoramas(&server), 6);
    assert_eq!(job_state(&server, job), "done");
    let (status, _) = server.json(&format!("/v1/panoramas/{second}"));
    assert_eq!(status, 200);
    assert!(part_files(&gallery).is_empty());

    // 6. A restart on a full disk comes up. Killed with an upload queued, restarted with no byte
    // free: opening writes nothing (the catalog's WAL stays as the killed server left it), the
    // server serves what is there, an upload is a 507 and `/readyz` says ingest waits for space;
    // once space is back the queued job is indexed.
    let (status, _, body) = upload(&server, &images[2], false, 2);
    assert_eq!(status, 202, "{body}");
    let queued = body["job_id"].as_i64().unwrap();
    server.kill();
    fs.leave_free(0);
    let wal = gallery.join("catalog.sqlite-wal");
    let wal_before = std::fs::read(&wal).unwrap();
    let log = root.path().join("restart.log");
    let env = [("PANOLOC_TRACE_PHASES", "1")];
    let stderr = std::fs::File::create(&log).unwrap().into();
    let mut server = Server::launch(common::server::Gallery::Dir(&gallery), &[], Some(ADMIN_TOKEN), &env, stderr);
    // The worker starts on the queued job once the gallery is open, and commits seconds later.
    wait_until("the restarted server opens the gallery", Duration::from_secs(120), || {
        let exited = server.child.try_wait().unwrap();
        let text = std::fs::read_to_string(&log).unwrap_or_default();
        assert!(exited.is_none(), "the server exited on a full disk ({exited:?}): {text}");
        text.contains("panoloc-phase ingest.encode")
    });
    assert!(std::fs::read(&wal).unwrap() == wal_before, "opening the gallery wrote to its catalog");
    server.wait_ready(Duration::from_secs(60));
    assert_eq!(served_panoramas(&server), 6);
    let (status, headers, body) = upload(&server, &images[3], false, 3);
    assert_eq!((status, body["error"]["code"].as_str()), (507, Some("insufficient_storage")), "{body}");
    assert!(headers.get("retry-after").is_some(), "{headers:?}");
    assert_eq!(server.json("/readyz").1["ingest"], "disk_full");
    std::fs::remove_file(fs.0.join("ballast")).unwrap();
    wait_until("the queued job is indexed once space is back", Duration::from_secs(180), || {
        job_state(&server, queued) != "queued"
    });
    assert_eq!(job_state(&server, queued), "done");
    assert_eq!(served_panoramas(&server), 7);
    assert_eq!(server.json("/readyz").1["ingest"], "ready");
}
