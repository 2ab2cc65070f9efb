//! `panoloc bench http`: a load generator for `POST /v1/localize` against a running server, or one it
//! starts itself on loopback.
//!
//! Closed-loop clients (1, 2, 8 by default; a refused client waits its `Retry-After`, as a phone
//! would) give the sustained QPS and p50/p99; then an open-loop run at a multiple of the best QPS
//! (4x) shows the shedding: the share of 503s, whether each has `Retry-After`, how fast they come,
//! and the accepted p99 against the unloaded one; then a closed-loop client checks the recovery.
//! RSS and open descriptors come from `/proc` when the server's pid is known.

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use clap::Args;
use serde::Serialize;

#[derive(Args)]
pub struct HttpBenchArgs {
    /// A running server (`http://HOST:PORT`); without it the bench starts `panoloc serve --gallery`.
    #[arg(long, conflicts_with = "gallery")]
    url: Option<String>,
    /// The gallery to serve on a free loopback port for the run.
    #[arg(long)]
    gallery: Option<PathBuf>,
    /// Extra `serve` flags for the server the bench starts, e.g. `--serve-arg=--max-wait-ms=600`.
    #[arg(long, allow_hyphen_values = true)]
    serve_arg: Vec<String>,
    /// The running server's pid, for RSS and descriptor figures.
    #[arg(long)]
    pid: Option<u32>,
    /// The query photo (JPEG, PNG or WebP); default a 640x480 view rendered from geovisio's 1.jpg.
    #[arg(long)]
    photo: Option<PathBuf>,
    /// Closed-loop client counts.
    #[arg(long, value_delimiter = ',', default_values_t = [1usize, 2, 8])]
    clients: Vec<usize>,
    /// Seconds per phase.
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    /// The open-loop rate, in multiples of the best sustained QPS.
    #[arg(long, default_value_t = 4.0)]
    overload: f64,
    /// Print the figures as one JSON line (after the table).
    #[arg(long)]
    json: bool,
    /// Instead of the load phases: issue 33's attacks, one after another, each beside an honest
    /// client; one JSON line an attack (`bench_hostile`).
    #[arg(long)]
    hostile: bool,
    /// With --hostile: honest photos under each attack.
    #[arg(long, default_value_t = 200)]
    hostile_requests: usize,
    /// With --hostile: attacking connections for the attacks at the connection limit's scale.
    #[arg(long, default_value_t = 200)]
    hostile_scale: usize,
    /// With --hostile: only the attacks whose names contain one of these (comma-separated).
    #[arg(long, value_delimiter = ',')]
    attack: Vec<String>,
    /// With --hostile: the attacking threads' niceness (0: they compete with the server for these
    /// cores; 19: they get only idle CPU, as attackers on other machines would take none).
    #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(i32).range(0..=19))]
    attacker_niceness: i32,
}

/// One request's outcome.
#[derive(Clone, Copy)]
pub(super) struct Sample {
    pub status: u16,
    pub ms: f64,
    pub retry_after: bool,
}

#[derive(Serialize)]
struct ClosedFigures {
    clients: usize,
    qps: f64,
    p50_ms: f64,
    p99_ms: f64,
    ok: usize,
    refused: usize,
    other: usize,
}

#[derive(Serialize)]
struct OpenFigures {
    rate_qps: f64,
    sent: usize,
    ok: usize,
    refused: usize,
    other: usize,
    refused_share: f64,
    /// Share of the 503s that carry Retry-After.
    retry_after_share: f64,
    refused_p50_ms: f64,
    refused_p99_ms: f64,
    accepted_qps: f64,
    accepted_p50_ms: f64,
    accepted_p99_ms: f64,
    /// accepted p99 / unloaded p99 (the 1-client run's).
    p99_ratio: f64,
}

#[derive(Serialize)]
struct Recovery {
    /// From the end of the overload until the first 200.
    first_ok_after_ms: f64,
    p50_ms: f64,
    ok: usize,
    refused: usize,
    other: usize,
}

#[derive(Serialize)]
pub(super) struct Proc {
    pub rss_mb: f64,
    pub peak_rss_mb: f64,
    pub fds: usize,
}

#[derive(Serialize)]
struct Figures {
    photo_bytes: usize,
    closed: Vec<ClosedFigures>,
    open: OpenFigures,
    recovery: Recovery,
    before: Option<Proc>,
    after: Option<Proc>,
}

pub fn run(args: HttpBenchArgs) -> anyhow::Result<()> {
    let photo = match &args.photo {
        Some(path) => std::fs::read(path).with_context(|| format!("reading {}", path.display()))?,
        None => default_photo()?,
    };
    let (base, pid, _child) = match (&args.url, &args.gallery) {
        (Some(url), _) => (url.trim_end_matches('/').to_string(), args.pid, None),
        (None, Some(gallery)) => {
            let child = Spawned::start(gallery, &args.serve_arg)?;
            (child.base.clone(), Some(child.child.id()), Some(child))
        }
        (None, None) => bail!("give --url of a running server or --gallery to serve"),
    };
    wait_ready(&base)?;
    let url = format!("{base}/v1/localize");
    let phase = Duration::from_secs_f64(args.seconds.max(0.5));
    // One warm-up request, so the first figures do not carry the server's first-use costs and the
    // server has measured its service time.
    let warm = post(&agent(), &url, &photo);
    if warm.status != 200 {
        bail!("POST {url}: status {} on the warm-up photo", warm.status);
    }
    if args.hostile {
        return super::bench_hostile::run(super::bench_hostile::HostileRun {
            base: &base,
            pid,
            photo: &photo,
            requests: args.hostile_requests.max(1),
            scale: args.hostile_scale.max(1),
            only: &args.attack,
            attacker_niceness: args.attacker_niceness,
        });
    }
    let before = pid.and_then(proc_figures);

    println!("# POST /v1/localize at {base}, a {} byte photo, {} s a phase", photo.len(), phase.as_secs_f64());
    println!("{:<24} {:>8} {:>9} {:>9} {:>6} {:>6} {:>6}", "phase", "QPS", "p50 ms", "p99 ms", "200", "503", "other");
    let mut closed = Vec::new();
    for &clients in &args.clients {
        let samples = closed_loop(&url, &photo, clients.max(1), phase, true);
        let figures = summarise_closed(clients.max(1), &samples, phase);
        println!(
            "{:<24} {:>8.2} {:>9.1} {:>9.1} {:>6} {:>6} {:>6}",
            format!("closed, {clients} client(s)"),
            figures.qps,
            figures.p50_ms,
            figures.p99_ms,
            figures.ok,
            figures.refused,
            figures.other
        );
        closed.push(figures);
    }
    let unloaded_p99 = closed.first().map_or(f64::NAN, |c| c.p99_ms);
    let best_qps = closed.iter().map(|c| c.qps).fold(0.0, f64::max).max(0.1);

    let rate = best_qps * args.overload;
    let samples = open_loop(&url, &photo, rate, phase);
    let open = summarise_open(rate, &samples, phase, unloaded_p99);
    let overload_end = Instant::now();
    println!(
        "{:<24} {:>8.2} {:>9.1} {:>9.1} {:>6} {:>6} {:>6}",
        format!("open, {rate:.1}/s offered"),
        open.accepted_qps,
        open.accepted_p50_ms,
        open.accepted_p99_ms,
        open.ok,
        open.refused,
        open.other
    );
    println!(
        "  503: {:.0} % of requests, {:.0} % with Retry-After, answered in p50 {:.1} / p99 {:.1} ms; accepted p99 {:.2}x the unloaded p99",
        open.refused_share * 100.0,
        open.retry_after_share * 100.0,
        open.refused_p50_ms,
        open.refused_p99_ms,
        open.p99_ratio
    );

    let recovery = recover(&url, &photo, overload_end, phase)?;
    println!(
        "{:<24} {:>8} {:>9.1} {:>9} {:>6} {:>6} {:>6}   first 200 {:.0} ms after the overload",
        "recovery, 1 client",
        "",
        recovery.p50_ms,
        "",
        recovery.ok,
        recovery.refused,
        recovery.other,
        recovery.first_ok_after_ms
    );
    let after = pid.and_then(proc_figures);
    if let (Some(b), Some(a)) = (&before, &after) {
        println!(
            "  server RSS {:.0} MB before, {:.0} MB after (peak {:.0} MB); {} descriptors before, {} after",
            b.rss_mb, a.rss_mb, a.peak_rss_mb, b.fds, a.fds
        );
    }
    if args.json {
        let figures = Figures { photo_bytes: photo.len(), closed, open, recovery, before, after };
        println!("{}", serde_json::to_string(&figures)?);
    }
    Ok(())
}

/// A 640x480 60° view of geovisio's first panorama, as JPEG (a phone-sized photo of a gallery place).
fn default_photo() -> anyhow::Result<Vec<u8>> {
    let panorama = panoloc::demo_data::ensure_geovisio()?.join("1.jpg");
    let image = panoloc::encoder::preprocess::open_image(&panorama, 1 << 30)?;
    let view = panoloc::windows::gnomonic::View::level(30.0, 60.0, 640, 480).render(&image);
    let mut out = Vec::new();
    view.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Jpeg)?;
    Ok(out)
}

/// `panoloc serve` on a free loopback port, killed when dropped.
struct Spawned {
    child: Child,
    base: String,
}

impl Spawned {
    fn start(gallery: &std::path::Path, extra: &[String]) -> anyhow::Result<Self> {
        let mut child = Command::new(std::env::current_exe()?)
            .arg("serve")
            .arg("--gallery")
            .arg(gallery)
            .args(["--addr", "127.0.0.1:0"])
            .args(extra)
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .context("starting panoloc serve")?;
        let mut line = String::new();
        BufReader::new(child.stdout.take().context("serve's stdout")?).read_line(&mut line)?;
        let Some(base) = line.trim().strip_prefix("listening on ").map(str::to_string) else {
            let _ = child.kill();
            bail!("panoloc serve printed {line:?}, not its address");
        };
        Ok(Self { child, base })
    }
}

impl Drop for Spawned {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub(super) fn agent() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .proxy(None)
        .timeout_global(Some(Duration::from_secs(60)))
        .build()
        .into()
}

fn wait_ready(base: &str) -> anyhow::Result<()> {
    let agent = agent();
    let start = Instant::now();
    loop {
        if let Ok(r) = agent.get(&format!("{base}/readyz")).call()
            && r.status() == 200
        {
            return Ok(());
        }
        if start.elapsed() > Duration::from_secs(180) {
            bail!("{base}/readyz not ready after 180 s");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// One raw-body localize; a transport error counts as status 0.
pub(super) fn post(agent: &ureq::Agent, url: &str, photo: &[u8]) -> Sample {
    let start = Instant::now();
    let outcome = agent.post(url).header("content-type", "image/jpeg").send(photo).and_then(|mut r| {
        let retry_after = r.headers().contains_key("retry-after");
        r.body_mut().read_to_vec()?;
        Ok((r.status().as_u16(), retry_after))
    });
    let (status, retry_after) = outcome.unwrap_or((0, false));
    Sample { status, ms: start.elapsed().as_secs_f64() * 1e3, retry_after }
}

/// `clients` threads, each sending its next photo when the last is answered; a refused one waits its
/// Retry-After when `honour_retry` (else 50 ms).
fn closed_loop(url: &str, photo: &[u8], clients: usize, phase: Duration, honour_retry: bool) -> Vec<Sample> {
    let deadline = Instant::now() + phase;
    let photo: Arc<[u8]> = photo.into();
    let threads: Vec<_> = (0..clients)
        .map(|_| {
            let (url, photo) = (url.to_string(), Arc::clone(&photo));
            std::thread::spawn(move || {
                let agent = agent();
                let mut samples = Vec::new();
                while Instant::now() < deadline {
                    let sample = post(&agent, &url, &photo);
                    samples.push(sample);
                    if sample.status != 200 {
                        let wait = if honour_retry && sample.retry_after { 1000 } else { 50 };
                        std::thread::sleep(Duration::from_millis(wait).min(deadline - Instant::now().min(deadline)));
                    }
                }
                samples
            })
        })
        .collect();
    threads.into_iter().flat_map(|t| t.join().unwrap_or_default()).collect()
}

/// Requests sent at a fixed `rate` for `phase`, each on its own thread, whether or not earlier ones
/// were answered (so the server, not the client, decides what is shed).
fn open_loop(url: &str, photo: &[u8], rate: f64, phase: Duration) -> Vec<Sample> {
    let photo: Arc<[u8]> = photo.into();
    let shared = agent();
    let start = Instant::now();
    let count = (rate * phase.as_secs_f64()).ceil() as usize;
    let mut threads = Vec::with_capacity(count);
    for i in 0..count {
        let at = start + Duration::from_secs_f64(i as f64 / rate);
        if let Some(wait) = at.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
        let (url, photo, agent) = (url.to_string(), Arc::clone(&photo), shared.clone());
        threads.push(std::thread::spawn(move || post(&agent, &url, &photo)));
    }
    threads.into_iter().filter_map(|t| t.join().ok()).collect()
}

/// After the overload: one closed-loop client for `phase`, and how soon the first 200 came.
fn recover(url: &str, photo: &[u8], overload_end: Instant, phase: Duration) -> anyhow::Result<Recovery> {
    let agent = agent();
    let mut first_ok = None;
    let mut waited = Vec::new();
    while first_ok.is_none() {
        let sample = post(&agent, url, photo);
        if sample.status == 200 {
            first_ok = Some(overload_end.elapsed());
        } else {
            waited.push(sample);
            if overload_end.elapsed() > Duration::from_secs(60) {
                bail!("no 200 within 60 s after the overload (last status {})", sample.status);
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }
    let mut samples = closed_loop(url, photo, 1, phase, true);
    samples.extend(waited);
    let mut ok: Vec<f64> = samples.iter().filter(|s| s.status == 200).map(|s| s.ms).collect();
    Ok(Recovery {
        first_ok_after_ms: first_ok.unwrap_or_default().as_secs_f64() * 1e3,
        p50_ms: percentile(&mut ok, 0.5),
        ok: ok.len(),
        refused: samples.iter().filter(|s| s.status == 503).count(),
        other: samples.iter().filter(|s| s.status != 200 && s.status != 503).count(),
    })
}

fn summarise_closed(clients: usize, samples: &[Sample], phase: Duration) -> ClosedFigures {
    let mut ok: Vec<f64> = samples.iter().filter(|s| s.status == 200).map(|s| s.ms).collect();
    ClosedFigures {
        clients,
        qps: ok.len() as f64 / phase.as_secs_f64(),
        p50_ms: percentile(&mut ok, 0.5),
        p99_ms: percentile(&mut ok, 0.99),
        ok: ok.len(),
        refused: samples.iter().filter(|s| s.status == 503).count(),
        other: samples.iter().filter(|s| s.status != 200 && s.status != 503).count(),
    }
}

fn summarise_open(rate: f64, samples: &[Sample], phase: Duration, unloaded_p99: f64) -> OpenFigures {
    let mut ok: Vec<f64> = samples.iter().filter(|s| s.status == 200).map(|s| s.ms).collect();
    let refused: Vec<&Sample> = samples.iter().filter(|s| s.status == 503).collect();
    let mut refused_ms: Vec<f64> = refused.iter().map(|s| s.ms).collect();
    let accepted_p99 = percentile(&mut ok, 0.99);
    OpenFigures {
        rate_qps: rate,
        sent: samples.len(),
        ok: ok.len(),
        refused: refused.len(),
        other: samples.len() - ok.len() - refused.len(),
        refused_share: refused.len() as f64 / samples.len().max(1) as f64,
        retry_after_share: refused.iter().filter(|s| s.retry_after).count() as f64 / refused.len().max(1) as f64,
        refused_p50_ms: percentile(&mut refused_ms, 0.5),
        refused_p99_ms: percentile(&mut refused_ms, 0.99),
        accepted_qps: ok.len() as f64 / phase.as_secs_f64(),
        accepted_p50_ms: percentile(&mut ok, 0.5),
        accepted_p99_ms: accepted_p99,
        p99_ratio: accepted_p99 / unloaded_p99,
    }
}

/// The nearest-rank percentile; 0 for no samples (so the JSON stays numbers).
pub(super) fn percentile(values: &mut [f64], q: f64) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    values.sort_by(f64::total_cmp);
    let rank = ((q * values.len() as f64).ceil() as usize).clamp(1, values.len());
    values[rank - 1]
}

/// The server's RSS, peak RSS and open descriptors, from /proc (Linux).
pub(super) fn proc_figures(pid: u32) -> Option<Proc> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let kb = |key: &str| -> Option<f64> {
        let line = status.lines().find(|l| l.starts_with(key))?;
        line.split_whitespace().nth(1)?.parse().ok()
    };
    let fds = std::fs::read_dir(format!("/proc/{pid}/fd")).ok()?.count();
    Some(Proc { rss_mb: kb("VmRSS:")? / 1024.0, peak_rss_mb: kb("VmHWM:")? / 1024.0, fds })
}

#[cfg(test)]
mod tests {
    use super::percentile;

    #[test]
    fn percentiles_are_nearest_rank() {
        let mut v: Vec<f64> = (1..=100).map(f64::from).rev().collect();
        assert_eq!(percentile(&mut v, 0.5), 50.0);
        assert_eq!(percentile(&mut v, 0.99), 99.0);
        assert_eq!(percentile(&mut [7.0], 0.99), 7.0);
        assert_eq!(percentile(&mut [], 0.5), 0.0);
    }
}
