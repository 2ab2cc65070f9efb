//! Several `panoloc serve` nodes on loopback over one PostgreSQL primary and a streaming replica of
//! it, both the test's own (`common::pg_cluster`: it stops the primary, which the shared test
//! server must never be): uploads seen across nodes and on the replica, a node killed with jobs in
//! hand, the database stopped and started under running nodes. And, ignored by default, ingest
//! throughput with one node and with two on the shared test server.

mod common;

use std::fs::File;
use std::io::Cursor;
use std::path::PathBuf;
use std::process::Stdio;
use std::time::{Duration, Instant};

use common::pg_cluster::{Instance, Workspace};
use common::server::{ADMIN_TOKEN, Gallery, Server, error_code, eventually, multipart, panoloc, rendered_view};
use serde_json::Value;

/// Short enough that a dead node's job passes on within a second or two, long enough that A's job
/// is still leased when the test reads the queue after A's kill.
const LEASE_S: &str = "1";
/// B's lease, renewed every 67 ms: shorter than any job's encoding (8 windows), whatever the
/// machine, so each job B indexes is renewed at least once (CI's jobs took under a third of 1 s).
const SHORT_LEASE_S: &str = "0.2";
/// The nodes' log filter: the ingest worker's lease renewals (debug) are counted.
const LOG: (&str, &str) = ("PANOLOC_LOG", "info,panoloc::api::ingest=debug");
/// Eight 60° views a panorama, 45° apart (no gaps between them), one bank: a fraction of the
/// default's encoder time, so the test fits a 2-core machine's minutes.
const WINDOW_FLAGS: [&str; 4] = ["--window-count", "8", "--banks", "none"];

fn localize(server: &Server, photo: &[u8]) -> (u16, Value) {
    let (ct, body) = multipart(&[("top_n", "3")], Some((photo, "image/jpeg")));
    let (status, _, body) = server.request("POST", "/v1/localize", Some(&ct), None, &body);
    (status, serde_json::from_slice(&body).unwrap_or_else(|_| panic!("not JSON: {}", String::from_utf8_lossy(&body))))
}

/// An admin upload; `wait`: answered once indexed. (status, job).
fn upload(server: &Server, image: &[u8], external_id: &str, lat: f64, wait: bool) -> (u16, Value) {
    let (lat, lon) = (lat.to_string(), "2.2945".to_string());
    let fields = [("lat", lat.as_str()), ("lon", lon.as_str()), ("external_id", external_id)];
    let (ct, body) = multipart(&fields, Some((image, "image/jpeg")));
    let path = if wait { "/v1/admin/panoramas?wait=true" } else { "/v1/admin/panoramas" };
    let (status, _, reply) = server.request("POST", path, Some(&ct), Some(ADMIN_TOKEN), &body);
    (status, serde_json::from_slice(&reply).unwrap_or_else(|_| panic!("not JSON: {}", String::from_utf8_lossy(&reply))))
}

fn job_state(server: &Server, job_id: i64) -> String {
    let (_, _, reply) = server.request("GET", &format!("/v1/admin/jobs/{job_id}"), None, Some(ADMIN_TOKEN), b"");
    let job: Value = serde_json::from_slice(&reply).unwrap();
    job["state"].as_str().unwrap_or_default().to_string()
}

/// A distinct synthetic 2:1 panorama (1024x512 JPEG): coloured blocks from a seeded generator.
fn synthetic_panorama(seed: u64) -> Vec<u8> {
    let mut rng = common::Lcg(seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1);
    let colours: Vec<[u8; 3]> = (0..64).map(|_| [0, 0, 0].map(|_: u8| (rng.next_f64() * 255.0) as u8)).collect();
    let image = image::RgbImage::from_fn(1024, 512, |x, y| {
        let block = ((y / 64) * 16 + x / 64) as usize;
        image::Rgb(colours[(block * 7 + (x as usize / 16) % 3) % colours.len()])
    });
    let mut out = Vec::new();
    image::DynamicImage::ImageRgb8(image).write_to(&mut Cursor::new(&mut out), image::ImageFormat::Jpeg).unwrap();
    out
}

/// The nodes' logs (each node's stderr goes to a file): printed when the test fails, so a
/// failure says what the nodes saw; the database's logs too.
struct Logs {
    dir: PathBuf,
    names: Vec<String>,
}

impl Logs {
    fn file(&mut self, name: &str) -> Stdio {
        self.names.push(name.to_string());
        Stdio::from(File::create(self.dir.join(format!("{name}.log"))).unwrap())
    }
}

impl Drop for Logs {
    fn drop(&mut self) {
        if !std::thread::panicking() {
            return;
        }
        for name in &self.names {
            let log = std::fs::read_to_string(self.dir.join(format!("{name}.log"))).unwrap_or_default();
            let lines: Vec<&str> = log.lines().filter(|l| !l.contains("route=/readyz")).collect();
            eprintln!("--- node {name}, last lines ---\n{}", lines[lines.len().saturating_sub(30)..].join("\n"));
        }
    }
}

fn node(url: &str, lease_s: &str, extra: &[&str], logs: &mut Logs, name: &str) -> Server {
    let mut flags = vec!["--rerank", "0", "--job-lease-s", lease_s];
    flags.extend_from_slice(extra);
    // Phase marks (`src/phase.rs`) tell the test when a job's encoding begins.
    let env = [LOG, ("PANOLOC_TRACE_PHASES", "1")];
    Server::start_at(Gallery::Database(url), &flags, Some(ADMIN_TOKEN), &env, logs.file(name))
}

impl Logs {
    /// How many lines of a node's log contain `needle`.
    fn count(&self, name: &str, needle: &str) -> usize {
        let log = std::fs::read_to_string(self.dir.join(format!("{name}.log"))).unwrap_or_default();
        log.lines().filter(|l| l.contains(needle)).count()
    }
}

/// Queued jobs whose lease has not lapsed.
fn leased_jobs(primary: &Instance) -> Vec<i64> {
    let rows = primary
        .psql("panoloc", "SELECT id FROM ingest_jobs WHERE state = 'queued' AND leased_until > now() ORDER BY id");
    rows.lines().map(|l| l.parse().unwrap()).collect()
}

fn count(primary: &Instance, sql: &str) -> i64 {
    primary.psql("panoloc", sql).parse().unwrap_or_else(|e| panic!("{sql}: {e}"))
}

#[test]
fn nodes_share_a_primary_and_a_replica_survive_a_kill_and_an_outage() {
    let Some(bin) = common::pg_cluster::binaries("multinode") else { return };
    let test_start = Instant::now();
    // Declared first, dropped last: after the servers and the instances in it.
    let workspace = Workspace::create();
    let mut logs = Logs { dir: workspace.path().to_path_buf(), names: Vec::new() };
    let mut primary = Instance::primary(&bin, &workspace, "primary");
    primary.psql("postgres", "CREATE DATABASE panoloc");
    primary.psql("panoloc", "CREATE EXTENSION vector");
    let url = primary.url("panoloc");
    let panoramas = common::geovisio_panoramas();
    let out = panoloc()
        .args(["index", "--database-url", &url])
        .args(WINDOW_FLAGS)
        .arg(&panoramas[0])
        .env("PANOLOC_LOG", "warn")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let indexed = test_start.elapsed();
    let replica = primary.replica(&workspace, "replica");
    let replica_url = replica.url("panoloc");
    eprintln!(
        "primary on {}, replica on {}: gallery indexed after {indexed:?}, replica up after {:?}",
        primary.port,
        replica.port,
        test_start.elapsed()
    );

    let a = node(&url, LEASE_S, &[], &mut logs, "a");
    let b = node(&url, SHORT_LEASE_S, &[], &mut logs, "b");
    let c = node(&replica_url, LEASE_S, &["--read-only"], &mut logs, "c");
    eprintln!("three nodes ready: {:?}", test_start.elapsed());

    // A panorama ingested through A is found by B, then by C once the replica has replayed it.
    let pano5 = std::fs::read(&panoramas[4]).unwrap();
    let (status, job) = upload(&a, &pano5, "geovisio-5", 48.8583, true);
    assert_eq!((status, job["state"].as_str()), (200, Some("done")), "{job}");
    let id5 = job["panorama_id"].as_i64().unwrap();
    let view5 = rendered_view(&panoramas[4], 90.0);
    let top = |server: &Server| {
        let (status, answer) = localize(server, &view5);
        assert_eq!(status, 200, "{answer}");
        answer["results"][0]["panorama_id"].as_i64()
    };
    assert_eq!(top(&a), Some(id5));
    let on_b =
        eventually(Duration::from_secs(10), "B sees A's upload", || b.json(&format!("/v1/panoramas/{id5}")).0 == 200);
    assert_eq!(top(&b), Some(id5), "B finds the panorama uploaded to A");
    let on_c = eventually(Duration::from_secs(20), "C sees A's upload through the replica", || {
        c.json(&format!("/v1/panoramas/{id5}")).0 == 200
    });
    assert_eq!(top(&c), Some(id5), "C finds it on the replica");
    eprintln!("A's upload seen by B after {} ms, by C (replica) after {} ms", on_b.as_millis(), on_c.as_millis());
    // The read-only node refuses writes, saying why, token or not.
    let (status, refused) = upload(&c, &synthetic_panorama(99), "refused", 48.0, false);
    assert_eq!((status, error_code(&refused)), (403, "admin_disabled"), "{refused}");
    assert!(refused["error"]["message"].as_str().unwrap().contains("--read-only"), "{refused}");
    let (status, _, _) = c.request("DELETE", &format!("/v1/admin/panoramas/{id5}"), None, Some(ADMIN_TOKEN), b"");
    assert_eq!(status, 403);

    // Uploads queued on A while B is stopped (SIGSTOP: every lease taken is A's). A is killed as
    // soon as it begins encoding its second job (a job takes hundreds of ms to encode): one job
    // done, one in its hands, the rest queued. B, resumed, finishes them all, each once.
    b.signal("STOP");
    let images: Vec<Vec<u8>> = (0..5).map(synthetic_panorama).collect();
    let encodes_before = logs.count("a", "panoloc-phase ingest.encode");
    let mut jobs = Vec::new();
    for (i, image) in images.iter().enumerate() {
        let (status, job) = upload(&a, image, &format!("synthetic-{i}"), 48.0 + i as f64 * 0.01, false);
        assert_eq!((status, job["state"].as_str()), (202, Some("queued")), "{job}");
        jobs.push(job["job_id"].as_i64().unwrap());
    }
    let start = Instant::now();
    while logs.count("a", "panoloc-phase ingest.encode") < encodes_before + 2 {
        assert!(start.elapsed() < Duration::from_secs(60), "A did not begin its second job within 60 s");
        std::thread::sleep(Duration::from_millis(5));
    }
    a.kill();
    let killed = Instant::now();
    let in_flight = leased_jobs(&primary);
    let left: Vec<i64> = primary
        .psql("panoloc", "SELECT id FROM ingest_jobs WHERE state = 'queued' ORDER BY id")
        .lines()
        .map(|l| l.parse().unwrap())
        .collect();
    assert_eq!(in_flight.len(), 1, "one job was in A's hands, its lease not lapsed: {in_flight:?} of {left:?}");
    assert!(left.len() >= 2, "jobs queued behind it: {left:?}");
    eprintln!("A killed holding job {in_flight:?}; jobs left to B: {left:?}");
    b.signal("CONT");
    let mut waiting = jobs.clone();
    eventually(Duration::from_secs(90), "B finishes A's jobs", || {
        waiting.retain(|&job| job_state(&b, job) != "done");
        waiting.is_empty()
    });
    eprintln!("B finished A's {} jobs {} ms after the kill", left.len(), killed.elapsed().as_millis());
    // Nothing acknowledged was lost, and nothing was indexed twice.
    let total = 2 + jobs.len() as i64;
    assert_eq!(count(&primary, "SELECT count(*) FROM panoramas"), total, "one panorama per image, no tombstones");
    assert_eq!(count(&primary, "SELECT count(*) FROM panoramas WHERE state = 'ready'"), total);
    assert_eq!(
        count(
            &primary,
            "SELECT count(*) FROM ingest_jobs j JOIN panoramas p ON p.id = j.panorama_id \
             WHERE j.state = 'done' AND p.state = 'ready' AND p.image_sha256 = j.image_sha256"
        ),
        1 + jobs.len() as i64,
        "each job done, under the panorama id it reserved"
    );
    assert_eq!(count(&primary, "SELECT count(*) FROM windows"), total * 8, "each panorama's windows once");
    eventually(Duration::from_secs(10), "B's view holds them all", || {
        b.json("/readyz").1["panoramas"].as_i64() == Some(total)
    });
    let renewals = logs.count("b", "lease renewed");
    eprintln!("B renewed its jobs' leases {renewals} times");
    assert!(renewals >= left.len(), "B renews the lease of each job it indexes (every third of {SHORT_LEASE_S} s)");

    // The primary stopped: B answers 503 on /readyz and localize; a node started meanwhile (A
    // again) too; the replica node reads on. Started again: both recover without a restart.
    primary.stop("fast");
    let stopped = Instant::now();
    let mut readyz = Value::Null;
    eventually(Duration::from_secs(20), "B's /readyz turns 503", || {
        let (status, body) = b.json("/readyz");
        readyz = body;
        status == 503
    });
    assert_eq!(error_code(&readyz), "store_unavailable", "{readyz}");
    let (status, answer) = localize(&b, &view5);
    assert_eq!((status, error_code(&answer)), (503, "store_unavailable"), "{answer}");
    let a2 = Server::launch(
        Gallery::Database(&url),
        &["--rerank", "0", "--job-lease-s", LEASE_S],
        Some(ADMIN_TOKEN),
        &[LOG],
        logs.file("a2"),
    );
    eventually(Duration::from_secs(30), "A, started with the database down, answers store_unavailable", || {
        let (status, body) = a2.json("/readyz");
        status == 503 && body["error"]["code"] == "store_unavailable"
    });
    let (status, answer) = localize(&a2, &view5);
    assert_eq!((status, error_code(&answer)), (503, "store_unavailable"), "{answer}");
    assert_eq!(c.json("/readyz").0, 200, "the replica node is ready while the primary is down");
    assert_eq!(top(&c), Some(id5), "and answers from the replica");
    eprintln!(
        "primary down: B and the new A answer 503 store_unavailable, C answers ({} ms)",
        stopped.elapsed().as_millis()
    );
    primary.start();
    let restarted = Instant::now();
    b.wait_ready(Duration::from_secs(30));
    let b_back = restarted.elapsed();
    assert_eq!(top(&b), Some(id5), "B searches again");
    a2.wait_ready(Duration::from_secs(90));
    let a_back = restarted.elapsed();
    let (status, job) = upload(&a2, &synthetic_panorama(7), "after-the-outage", 48.5, true);
    assert_eq!((status, job["state"].as_str()), (200, Some("done")), "{job}");
    let id = job["panorama_id"].as_i64().unwrap();
    eventually(Duration::from_secs(10), "B sees the new A's upload", || {
        b.json(&format!("/v1/panoramas/{id}")).0 == 200
    });
    eprintln!(
        "primary restarted: B ready after {} ms, the A started during the outage after {} ms; test took {:?}",
        b_back.as_millis(),
        a_back.as_millis(),
        test_start.elapsed()
    );
}

/// Ingest throughput, one node against two over one database (a fresh one each on the shared test
/// server): N synthetic panoramas uploaded without waiting, spread over the nodes, timed from the
/// first upload to the last job done. `cargo test --test multinode -- --ignored --nocapture`;
/// PANOLOC_BENCH_PANORAMAS sets N (default 16).
#[test]
#[ignore = "a measurement: run it on purpose"]
fn ingest_throughput_with_one_node_and_with_two() {
    let n: usize = std::env::var("PANOLOC_BENCH_PANORAMAS").ok().and_then(|v| v.parse().ok()).unwrap_or(16);
    let rt = tokio::runtime::Runtime::new().unwrap();
    let images: Vec<Vec<u8>> = (0..n as u64).map(|i| synthetic_panorama(1000 + i)).collect();
    let seed = &common::geovisio_panoramas()[0];
    let mut figures = Vec::new();
    for nodes in [1, 2] {
        let Some(url) = rt.block_on(common::postgres::fresh_database("ingest_throughput")) else { return };
        let out = panoloc()
            .args(["index", "--database-url", &url])
            .args(WINDOW_FLAGS)
            .arg(seed)
            .env("PANOLOC_LOG", "warn")
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let servers: Vec<Server> = (0..nodes)
            .map(|_| {
                Server::start_at(
                    Gallery::Database(&url),
                    &["--rerank", "0"],
                    Some(ADMIN_TOKEN),
                    &[("PANOLOC_LOG", "warn")],
                    Stdio::inherit(),
                )
            })
            .collect();
        let start = Instant::now();
        let mut jobs = Vec::new();
        for (i, image) in images.iter().enumerate() {
            let (status, job) =
                upload(&servers[i % nodes], image, &format!("bench-{i}"), 48.0 + i as f64 * 1e-3, false);
            assert_eq!(status, 202, "{job}");
            jobs.push(job["job_id"].as_i64().unwrap());
        }
        let uploaded = start.elapsed();
        let mut waiting = jobs.clone();
        eventually(Duration::from_secs(1800), "every upload indexed", || {
            waiting.retain(|&job| job_state(&servers[0], job) != "done");
            std::thread::sleep(Duration::from_millis(100));
            waiting.is_empty()
        });
        let seconds = start.elapsed().as_secs_f64();
        let per_minute = n as f64 / seconds * 60.0;
        eprintln!(
            "{nodes} node(s): {n} panoramas (1024x512, 8 windows) uploaded in {:.2} s, all indexed in {seconds:.1} s: \
             {per_minute:.1} panoramas/min",
            uploaded.as_secs_f64()
        );
        figures.push((nodes, seconds, per_minute));
    }
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    eprintln!("on {cores} cores: {figures:?}; two nodes / one: {:.2}x", figures[1].2 / figures[0].2);
}
