//! A crash at any point of indexing leaves a consistent gallery: each panorama fully indexed or
//! absent. The indexer runs as a child process and is killed (SIGKILL) at staggered moments.

mod common;

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::geovisio_panoramas;
use panoloc::gallery::{Access, Gallery, StoreView};

fn index_command(gallery: &Path) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_panoloc"));
    // Seal after every panorama, so kills also land while segments and graphs are written.
    cmd.arg("index").arg("--gallery").arg(gallery).arg("--seal-threshold").arg("16");
    cmd.args(geovisio_panoramas()).stdout(Stdio::null()).stderr(Stdio::null());
    cmd
}

/// Opens the gallery as a writer (which sweeps crash leftovers) and checks every promise.
async fn check_consistent(dir: &Path) -> usize {
    if !dir.join("catalog.sqlite").exists() {
        return 0;
    }
    // With the settings `index` uses: a kill before a new gallery recorded them leaves a catalog
    // without them, which the next `index` run (like this open) completes.
    let encoder = common::default_encoder_config();
    let config = common::default_gallery_config(&encoder);
    let gallery = Gallery::open(dir, Access::Write, Some(&config)).await.unwrap();
    let problems = gallery.verify().await.unwrap();
    assert!(problems.is_empty(), "{problems:?}");
    let snapshot = gallery.snapshot();
    let planned = config.windows.count as usize * config.windows.bank_count();
    for p in snapshot.panoramas() {
        assert_eq!(p.windows.count() as usize, planned, "panorama {} is fully indexed", p.id);
        assert_eq!(snapshot.window_scores(&[p], &vec![0.0; encoder.dim()]).unwrap()[0].len(), planned);
    }
    let leftovers: Vec<_> = std::fs::read_dir(dir.join("segments"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".part"))
        .collect();
    assert!(leftovers.is_empty(), "swept: {leftovers:?}");
    snapshot.panorama_count()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn killing_the_indexer_at_any_moment_leaves_a_consistent_gallery() {
    let dir = tempfile::tempdir().unwrap();
    let gallery = dir.path().join("g");
    // How long a full run takes here, to spread the kills over it.
    let start = Instant::now();
    let clean = tempfile::tempdir().unwrap();
    assert!(index_command(&clean.path().join("g")).status().unwrap().success());
    let full = start.elapsed();

    let mut counts = Vec::new();
    let mut finished = false;
    for step in 1..=12 {
        let mut child = index_command(&gallery).spawn().unwrap();
        let kill_at = full.mul_f64(f64::from(step) / 14.0);
        let deadline = Instant::now() + kill_at;
        while Instant::now() < deadline {
            if child.try_wait().unwrap().is_some() {
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        let _ = child.kill();
        let status = child.wait().unwrap();
        let count = check_consistent(&gallery).await;
        counts.push(count);
        if status.success() {
            finished = true;
            break;
        }
    }
    println!("panoramas after each kill: {counts:?} (a full run takes {full:?})");
    assert!(counts.windows(2).all(|w| w[0] <= w[1]), "an acknowledged panorama is never lost: {counts:?}");
    if !finished {
        assert!(index_command(&gallery).status().unwrap().success(), "a run after the crashes completes");
    }
    assert_eq!(check_consistent(&gallery).await, 5);
}

/// Rounds of kill -9 against the server during ingest.
const SERVER_ROUNDS: usize = 10;
/// Fixes the moments of the kills, so a failure can be replayed.
const SERVER_SEED: u64 = 0x17_c0ffee;

/// A running `panoloc serve` whose stderr (with the phase marks) goes to `log`.
struct Serve {
    child: std::process::Child,
    base: String,
}

fn serve(gallery: &Path, log: &Path) -> Serve {
    use std::io::BufRead;
    let mut child = Command::new(env!("CARGO_BIN_EXE_panoloc"))
        .arg("serve")
        .arg("--gallery")
        .arg(gallery)
        .args(["--addr", "127.0.0.1:0", "--seal-threshold", "8", "--rerank", "0"])
        .env("PANOLOC_ADMIN_TOKEN", common::server::ADMIN_TOKEN)
        .env("PANOLOC_TRACE_PHASES", "1")
        .env_remove("PANOLOC_READ_ONLY")
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(log).unwrap())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
    let base = line.trim().strip_prefix("listening on ").unwrap_or_else(|| panic!("unexpected {line:?}")).to_string();
    let server = Serve { child, base };
    let start = Instant::now();
    while http(&server.base, "GET", "/readyz", None).map(|r| r.0) != Some(200) {
        assert!(start.elapsed() < Duration::from_secs(60), "server not ready");
        std::thread::sleep(Duration::from_millis(50));
    }
    server
}

fn agent() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(30)))
        .build()
        .into()
}

/// (status, JSON body); None when the connection failed (the server was killed).
fn http(base: &str, method: &str, path: &str, body: Option<(&str, Vec<u8>)>) -> Option<(u16, serde_json::Value)> {
    let mut builder = ureq::http::Request::builder().method(method).uri(format!("{base}{path}"));
    builder = builder.header("authorization", format!("Bearer {}", common::server::ADMIN_TOKEN));
    if let Some((ct, _)) = &body {
        builder = builder.header("content-type", *ct);
    }
    let request = builder.body(body.map(|b| b.1).unwrap_or_default()).unwrap();
    let mut response = agent().run(request).ok()?;
    let bytes = response.body_mut().read_to_vec().ok()?;
    Some((response.status().as_u16(), serde_json::from_slice(&bytes).unwrap_or(serde_json::Value::Null)))
}

/// Jobs queued or running, from `/metrics`.
fn indexing_backlog(base: &str) -> Option<i64> {
    let mut response = agent().get(format!("{base}/metrics")).call().ok()?;
    let text = response.body_mut().read_to_string().ok()?;
    text.lines()
        .find_map(|l| l.strip_prefix("panoloc_indexing_backlog "))
        .and_then(|v| v.trim().parse::<f64>().ok())
        .map(|v| v as i64)
}

/// Distinct 1024x512 panoramas (JPEG), from geovisio's fifth with a numbered mark.
fn distinct_panorama(base: &image::RgbImage, n: usize) -> Vec<u8> {
    let mut image = base.clone();
    for bit in 0..16 {
        let on = (n >> bit) & 1 == 1;
        for y in 0..8 {
            for x in 0..8 {
                image.put_pixel(bit * 8 + x, y as u32, image::Rgb(if on { [255, 255, 255] } else { [0, 0, 0] }));
            }
        }
    }
    let mut out = std::io::Cursor::new(Vec::new());
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 85).encode_image(&image).unwrap();
    out.into_inner()
}

/// What an upload came to, from the client's side.
#[derive(Debug, Clone, PartialEq)]
enum Sent {
    /// 202 (or 200): the panorama id it was given.
    Acknowledged(i64),
    /// The connection broke before an answer: it may or may not have been stored.
    InDoubt,
}

/// The write steps a kill is aimed at, in the order an upload meets them.
const PHASES: [&str; 8] = [
    "upload.image_write",
    "upload.job_commit",
    "ingest.encode",
    "add.image_write",
    "add.catalog_commit",
    "seal.segment_write",
    "seal.graph_write",
    "seal.catalog_commit",
];

/// The phase marks the server has written to its log so far.
fn phases(log: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(log).unwrap_or_default();
    text.lines().filter_map(|l| l.strip_prefix("panoloc-phase ")).map(str::to_string).collect()
}

/// The last step each side began before the kill: the upload handler's and the ingest worker's.
fn last_phases(log: &Path) -> (String, String) {
    let all = phases(log);
    let last = |upload: bool| {
        all.iter().rev().find(|p| p.starts_with("upload.") == upload).cloned().unwrap_or_else(|| "-".into())
    };
    (last(true), last(false))
}

/// Opens the gallery as the next writer would (sweeping crash leftovers) and checks every promise
/// against what the clients were told. Returns (live panoramas, queued jobs).
async fn check_uploads(dir: &Path, sent: &std::collections::BTreeMap<String, Sent>, windows: usize) -> (usize, usize) {
    let gallery = Gallery::open(dir, Access::Write, None).await.unwrap();
    let problems = gallery.verify().await.unwrap();
    assert!(problems.is_empty(), "{problems:?}");
    let snapshot = gallery.snapshot();
    let queued = gallery.queued_jobs().await.unwrap();
    let mut by_external: std::collections::BTreeMap<String, Vec<i64>> = Default::default();
    for p in snapshot.panoramas() {
        assert_eq!(p.windows.count() as usize, windows, "panorama {} is fully indexed", p.id);
        if let Some(e) = &p.external_id {
            by_external.entry(e.clone()).or_default().push(p.id);
        }
    }
    let queued_ids: std::collections::BTreeSet<i64> = queued.iter().map(|j| j.panorama_id).collect();
    for (external, outcome) in sent {
        let live = by_external.get(external).cloned().unwrap_or_default();
        assert!(live.len() <= 1, "{external} is indexed once, not {live:?}");
        if let Sent::Acknowledged(id) = outcome {
            assert!(
                live == [*id] || (live.is_empty() && queued_ids.contains(id)),
                "acknowledged {external} (panorama {id}) is indexed or queued: live {live:?}"
            );
        }
    }
    // Nothing half-present: every stored image is a live panorama's or a queued job's.
    let mut named: std::collections::BTreeSet<std::path::PathBuf> =
        snapshot.panoramas().map(|p| gallery.image_path(p)).collect();
    named.extend(queued.iter().map(|j| dir.join(&j.image_path)));
    let mut stored = std::collections::BTreeSet::new();
    for shard in std::fs::read_dir(dir.join("images")).unwrap() {
        for file in std::fs::read_dir(shard.unwrap().path()).unwrap() {
            stored.insert(file.unwrap().path());
        }
    }
    assert_eq!(stored, named, "stored images are exactly those the catalog names");
    (snapshot.panorama_count(), queued.len())
}

fn cli_verify(gallery: &Path) {
    let out =
        Command::new(env!("CARGO_BIN_EXE_panoloc")).args(["gallery", "verify", "--gallery"]).arg(gallery).output();
    let out = out.unwrap();
    assert!(out.status.success(), "gallery verify: {}", String::from_utf8_lossy(&out.stdout));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn killing_the_server_mid_ingest_loses_no_acknowledged_upload() {
    use std::sync::{Arc, Mutex};
    let dir = tempfile::tempdir().unwrap();
    let gallery = dir.path().join("g");
    // A gallery of its own with 8 windows a panorama (one bank) and a seal after every panorama,
    // so an upload's life is short and a kill meets every step: image, job, encode, commit, seal.
    let status = Command::new(env!("CARGO_BIN_EXE_panoloc"))
        .args(["index", "--window-count", "8", "--banks", "none", "--seal-threshold", "8", "--gallery"])
        .arg(&gallery)
        .arg(common::geovisio("1.jpg"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(status.success());
    let source = panoloc::encoder::preprocess::open_image(&common::geovisio("5.jpg"), 1 << 30).unwrap();
    let base = image::imageops::resize(&source, 1024, 512, image::imageops::FilterType::Triangle);

    let mut rng = panoloc::rng::Rng::new(SERVER_SEED);
    let sent: Arc<Mutex<std::collections::BTreeMap<String, Sent>>> = Default::default();
    let next = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    // Acknowledged but not yet seen indexed, across rounds; at most two, so the backlog stays
    // short and a kill meets the worker busy with them.
    let outstanding: Arc<Mutex<std::collections::VecDeque<i64>>> = Default::default();
    let mut kills = Vec::new();
    let started = Instant::now();
    for round in 0..SERVER_ROUNDS {
        let log = dir.path().join(format!("serve-{round}.log"));
        let mut server = serve(&gallery, &log);
        let uploader = {
            let (base_url, sent, next, base) =
                (server.base.clone(), Arc::clone(&sent), Arc::clone(&next), base.clone());
            let outstanding = Arc::clone(&outstanding);
            std::thread::spawn(move || {
                loop {
                    loop {
                        let oldest = {
                            let queue = outstanding.lock().unwrap();
                            if queue.len() < 2 {
                                break;
                            }
                            queue[0]
                        };
                        match http(&base_url, "GET", &format!("/v1/panoramas/{oldest}"), None) {
                            Some((200, _)) => {
                                outstanding.lock().unwrap().pop_front();
                            }
                            Some(_) => std::thread::sleep(Duration::from_millis(20)),
                            None => return,
                        }
                    }
                    let n = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                    let external = format!("crash-{n:04}");
                    let lat = format!("{}", 48.0 + n as f64 * 1e-4);
                    let image = distinct_panorama(&base, n);
                    let (ct, body) = common::server::multipart(
                        &[("lat", &lat), ("lon", "2.0"), ("external_id", &external)],
                        Some((&image, "image/jpeg")),
                    );
                    sent.lock().unwrap().insert(external.clone(), Sent::InDoubt);
                    match http(&base_url, "POST", "/v1/admin/panoramas", Some((&ct, body))) {
                        Some((202 | 200, json)) => {
                            let id = json["panorama_id"].as_i64().unwrap();
                            sent.lock().unwrap().insert(external, Sent::Acknowledged(id));
                            outstanding.lock().unwrap().push_back(id);
                        }
                        Some((status, json)) => panic!("upload {external}: {status} {json}"),
                        None => return,
                    }
                }
            })
        };
        // Aim at a step: wait for the server to begin it (at most 8 s), then up to 5 ms more.
        let aim = PHASES[rng.below(PHASES.len())];
        let seen_before = phases(&log).iter().filter(|p| *p == aim).count();
        let after = Duration::from_micros(rng.below(5000) as u64);
        let aimed = Instant::now();
        let mut hit = false;
        while aimed.elapsed() < Duration::from_secs(8) {
            if phases(&log).iter().filter(|p| *p == aim).count() > seen_before {
                hit = true;
                break;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        std::thread::sleep(after);
        server.child.kill().unwrap();
        server.child.wait().unwrap();
        uploader.join().unwrap();
        let (upload_phase, worker_phase) = last_phases(&log);
        let snapshot = sent.lock().unwrap().clone();
        let in_doubt = snapshot.values().filter(|s| **s == Sent::InDoubt).count();
        let (live, queued) = check_uploads(&gallery, &snapshot, 8).await;
        cli_verify(&gallery);
        kills.push((
            hit,
            format!(
                "round {round}: aimed at {aim}{} +{after:.1?}; last begun: worker {worker_phase}, upload handler \
                 {upload_phase}; after restart {live} live, {queued} queued, {in_doubt} uploads in doubt so far",
                if hit { "" } else { " (not reached in 8 s)" }
            ),
        ));
    }
    // A last start indexes what is still queued; SIGTERM then stops it cleanly.
    let log = dir.path().join("serve-final.log");
    let server = serve(&gallery, &log);
    let acknowledged: Vec<i64> = sent
        .lock()
        .unwrap()
        .values()
        .filter_map(|s| match s {
            Sent::Acknowledged(id) => Some(*id),
            Sent::InDoubt => None,
        })
        .collect();
    let deadline = Instant::now() + Duration::from_secs(120);
    for id in &acknowledged {
        while http(&server.base, "GET", &format!("/v1/panoramas/{id}"), None).map(|r| r.0) != Some(200) {
            assert!(Instant::now() < deadline, "acknowledged panorama {id} was never indexed");
            std::thread::sleep(Duration::from_millis(100));
        }
    }
    // Uploads cut off after their job committed are queued too; the last start indexes them as well.
    while indexing_backlog(&server.base) != Some(0) {
        assert!(Instant::now() < deadline, "the queue never drained");
        std::thread::sleep(Duration::from_millis(100));
    }
    let mut child = server.child;
    let _ = Command::new("kill").arg("-TERM").arg(child.id().to_string()).status();
    assert!(child.wait().unwrap().success());
    let sent = sent.lock().unwrap().clone();
    let (live, queued) = check_uploads(&gallery, &sent, 8).await;
    cli_verify(&gallery);
    let in_doubt = sent.values().filter(|s| **s == Sent::InDoubt).count();
    println!("kill -9 rounds (seed {SERVER_SEED:#x}):");
    for (_, k) in &kills {
        println!("  {k}");
    }
    println!(
        "{} uploads acknowledged, {in_doubt} cut off by a kill; after restart {live} live panoramas (1 from \
         the start), {queued} queued, none lost, none twice; {:.1?} in all",
        acknowledged.len(),
        started.elapsed()
    );
    assert_eq!(queued, 0);
    assert!(live > acknowledged.len(), "every acknowledged upload is live, beside the first panorama");
    let mid_write = kills.iter().filter(|(hit, _)| *hit).count();
    assert!(mid_write * 2 >= SERVER_ROUNDS, "most kills land in the step they aimed at: {kills:#?}");
}
