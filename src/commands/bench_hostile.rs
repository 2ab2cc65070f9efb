//! `panoloc bench http --hostile`: the attacks of issue 33 against a server, each beside an honest
//! client, and what the honest client saw.
//!
//! The honest client sends its photos one after another (closed loop, no retries); first alone,
//! then under each attack. Attackers come from many source addresses (127.0.0.2 and up when the
//! server is on loopback), so a per-address limit alone cannot be what holds. One JSON line an
//! attack: the honest share answered 200, their p50/p99, and the p50 against the unloaded one.

use std::io::Write;
use std::net::{IpAddr, Ipv4Addr, SocketAddr, TcpStream};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::Context;
use serde::Serialize;

use super::bench_http::{Sample, agent, percentile, post, proc_figures};

/// What the hostile run needs of `bench http`'s arguments.
pub struct HostileRun<'a> {
    pub base: &'a str,
    pub pid: Option<u32>,
    pub photo: &'a [u8],
    /// Honest requests under each attack.
    pub requests: usize,
    /// Attacking connections for the attacks at the connection limit's scale.
    pub scale: usize,
    /// Only the attacks whose names contain one of these (all when empty).
    pub only: &'a [String],
    /// The attacking threads' OS niceness: 0 lets them take CPU from the server as a local
    /// process would; 19 leaves them only idle CPU, closer to attackers on other machines.
    pub attacker_niceness: i32,
}

#[derive(Serialize)]
struct AttackFigures {
    attack: &'static str,
    attackers: usize,
    honest: usize,
    ok: usize,
    ok_share: f64,
    p50_ms: f64,
    p99_ms: f64,
    /// p50 over the unloaded p50 (measured in this run).
    p50_ratio: f64,
    /// Statuses other than 200 the honest client got, and how often.
    failures: std::collections::BTreeMap<u16, usize>,
    /// Requests or connections the attackers made.
    attacker_attempts: u64,
    peak_rss_mb: Option<f64>,
    rss_mb_after: Option<f64>,
}

/// What one attacking thread does once (thread `i`; it is called again until stopped).
type AttackStep = Arc<dyn Fn(&Target, usize, &AtomicBool) + Send + Sync>;

/// An attack: a name and its threads' step.
struct Attack {
    name: &'static str,
    threads: usize,
    run: AttackStep,
}

/// Where the attackers aim, and what they know of the gallery.
struct Target {
    addr: SocketAddr,
    /// Panorama ids with their width, largest first.
    panoramas: Vec<(i64, u64)>,
    attempts: AtomicU64,
}

impl Target {
    /// A connection from the `i`-th source address (only on loopback; else the default one).
    fn connect(&self, i: usize, rcvbuf: Option<usize>) -> std::io::Result<TcpStream> {
        self.attempts.fetch_add(1, Ordering::Relaxed);
        let socket = socket2::Socket::new(socket2::Domain::for_address(self.addr), socket2::Type::STREAM, None)?;
        if let Some(bytes) = rcvbuf {
            socket.set_recv_buffer_size(bytes)?;
        }
        if self.addr.ip() == IpAddr::V4(Ipv4Addr::LOCALHOST) {
            let host = 2 + (i % 240) as u8;
            socket.bind(&SocketAddr::from((Ipv4Addr::new(127, 0, 0, host), 0)).into())?;
        }
        socket.connect_timeout(&self.addr.into(), Duration::from_secs(5))?;
        let stream: TcpStream = socket.into();
        stream.set_read_timeout(Some(Duration::from_secs(30)))?;
        stream.set_write_timeout(Some(Duration::from_secs(30)))?;
        Ok(stream)
    }
}

pub fn run(hostile: HostileRun<'_>) -> anyhow::Result<()> {
    let addr: SocketAddr = hostile
        .base
        .strip_prefix("http://")
        .context("--hostile needs an http:// server")?
        .parse()
        .context("--hostile needs the server as http://IP:PORT")?;
    let target = Arc::new(Target { addr, panoramas: panoramas(hostile.base)?, attempts: AtomicU64::new(0) });
    anyhow::ensure!(!target.panoramas.is_empty(), "the gallery has no panoramas to aim at");
    let url = format!("{}/v1/localize", hostile.base);

    let unloaded = honest(&url, hostile.photo, hostile.requests);
    let unloaded_p50 = percentile(&mut ok_ms(&unloaded), 0.5);
    println!(
        "# honest client: {} photos of {} bytes one after another; unloaded p50 {unloaded_p50:.1} ms; attackers at nice {}",
        hostile.requests,
        hostile.photo.len(),
        hostile.attacker_niceness
    );
    println!("{:<22} {:>9} {:>8} {:>9} {:>9} {:>7}", "attack", "attackers", "200 %", "p50 ms", "p99 ms", "p50 x");
    let selected = attacks(hostile.scale)
        .into_iter()
        .filter(|a| hostile.only.is_empty() || hostile.only.iter().any(|o| a.name.contains(o.as_str())));
    for attack in selected {
        target.attempts.store(0, Ordering::Relaxed);
        let running = Running::start(&attack, &target, hostile.attacker_niceness);
        // Attackers take their places first.
        std::thread::sleep(Duration::from_secs(2));
        let samples = honest(&url, hostile.photo, hostile.requests);
        let peak = hostile.pid.and_then(proc_figures);
        running.stop();
        let after = hostile.pid.and_then(proc_figures);
        let mut ok = ok_ms(&samples);
        let mut failures = std::collections::BTreeMap::new();
        for s in samples.iter().filter(|s| s.status != 200) {
            *failures.entry(s.status).or_insert(0) += 1;
        }
        let (p50, p99) = (percentile(&mut ok, 0.5), percentile(&mut ok, 0.99));
        let figures = AttackFigures {
            attack: attack.name,
            attackers: attack.threads,
            honest: samples.len(),
            ok: ok.len(),
            ok_share: ok.len() as f64 / samples.len().max(1) as f64,
            p50_ms: p50,
            p99_ms: p99,
            p50_ratio: p50 / unloaded_p50,
            failures,
            attacker_attempts: target.attempts.load(Ordering::Relaxed),
            peak_rss_mb: peak.as_ref().map(|p| p.peak_rss_mb),
            rss_mb_after: after.as_ref().map(|p| p.rss_mb),
        };
        println!(
            "{:<22} {:>9} {:>8.1} {:>9.1} {:>9.1} {:>7.2}",
            figures.attack,
            figures.attackers,
            figures.ok_share * 100.0,
            p50,
            p99,
            figures.p50_ratio
        );
        println!("{}", serde_json::to_string(&figures)?);
        // Let the server close what the attack left before the next one.
        std::thread::sleep(Duration::from_secs(2));
    }
    Ok(())
}

fn ok_ms(samples: &[Sample]) -> Vec<f64> {
    samples.iter().filter(|s| s.status == 200).map(|s| s.ms).collect()
}

/// `count` honest photos, one after another, each on a fresh connection's worth of retries: none.
fn honest(url: &str, photo: &[u8], count: usize) -> Vec<Sample> {
    let agent = agent();
    (0..count).map(|_| post(&agent, url, photo)).collect()
}

fn panoramas(base: &str) -> anyhow::Result<Vec<(i64, u64)>> {
    let mut response = agent().get(&format!("{base}/v1/panoramas?limit=1000")).call()?;
    let list: serde_json::Value = serde_json::from_slice(&response.body_mut().read_to_vec()?)?;
    let mut out: Vec<(i64, u64)> = list["panoramas"]
        .as_array()
        .map(|a| a.iter().filter_map(|p| Some((p["id"].as_i64()?, p["width"].as_u64()?))).collect())
        .unwrap_or_default();
    out.sort_by_key(|&(_, width)| std::cmp::Reverse(width));
    Ok(out)
}

struct Running {
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
}

impl Running {
    fn start(attack: &Attack, target: &Arc<Target>, niceness: i32) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let threads = (0..attack.threads)
            .map(|i| {
                let (stop, target, run) = (Arc::clone(&stop), Arc::clone(target), Arc::clone(&attack.run));
                std::thread::spawn(move || {
                    panoloc::api::pool::lower_this_threads_priority(niceness);
                    while !stop.load(Ordering::SeqCst) {
                        run(&target, i, &stop);
                    }
                })
            })
            .collect();
        Self { stop, threads }
    }

    fn stop(self) {
        self.stop.store(true, Ordering::SeqCst);
        for thread in self.threads {
            let _ = thread.join();
        }
    }
}

/// Sleeps `total` in short steps, returning early once stopped.
fn pause(total: Duration, stop: &AtomicBool) {
    let end = Instant::now() + total;
    while !stop.load(Ordering::SeqCst) && Instant::now() < end {
        std::thread::sleep(Duration::from_millis(50).min(end - Instant::now().min(end)));
    }
}

/// Writes `head`, then `byte` every `gap` until the server cuts it or the attack stops.
fn trickle(target: &Target, i: usize, head: &[u8], gap: Duration, stop: &AtomicBool) {
    let Ok(mut stream) = target.connect(i, None) else {
        pause(Duration::from_millis(200), stop);
        return;
    };
    if stream.write_all(head).is_err() {
        return;
    }
    while !stop.load(Ordering::SeqCst) && stream.write_all(b"x").is_ok() {
        pause(gap, stop);
    }
}

/// One GET, its answer read to the end; a refused connection waits a little.
fn get(target: &Target, i: usize, path: &str, stop: &AtomicBool) {
    let Ok(mut stream) = target.connect(i, None) else {
        pause(Duration::from_millis(200), stop);
        return;
    };
    let request = format!("GET {path} HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n");
    if stream.write_all(request.as_bytes()).is_ok() {
        let _ = std::io::copy(&mut stream, &mut std::io::sink());
    }
}

/// A body sent whole in 4 KiB pieces, the answer read.
fn send_body(target: &Target, i: usize, head: &str, body: &[u8], stop: &AtomicBool) {
    let Ok(mut stream) = target.connect(i, None) else {
        pause(Duration::from_millis(200), stop);
        return;
    };
    let head = format!("{head}content-length: {}\r\nconnection: close\r\n\r\n", body.len());
    if stream.write_all(head.as_bytes()).is_err() {
        return;
    }
    for piece in body.chunks(4096) {
        if stop.load(Ordering::SeqCst) || stream.write_all(piece).is_err() {
            break;
        }
    }
    let _ = std::io::copy(&mut stream, &mut std::io::sink());
}

fn attacks(scale: usize) -> Vec<Attack> {
    let photo_head =
        b"POST /v1/localize HTTP/1.1\r\nhost: x\r\ncontent-type: image/jpeg\r\ncontent-length: 1000000\r\n\r\n";
    let boundary = "hostileboundary";
    let endless_header = {
        let mut body =
            format!("--{boundary}\r\ncontent-disposition: form-data; name=\"image\"\r\nx-pad: ").into_bytes();
        body.resize(15 << 20, b'a');
        Arc::new(body)
    };
    let long_name = {
        let name = "n".repeat(1 << 20);
        let body = format!(
            "--{boundary}\r\ncontent-disposition: form-data; name=\"{name}\"\r\n\r\nvalue\r\n--{boundary}--\r\n"
        );
        Arc::new(body.into_bytes())
    };
    let form_head =
        format!("POST /v1/localize HTTP/1.1\r\nhost: x\r\ncontent-type: multipart/form-data; boundary={boundary}\r\n");
    let png_bomb = Arc::new(sixteen_bit_png(7071, 7071));
    let mut out = vec![
        Attack {
            name: "slow_body_3",
            threads: 3,
            run: Arc::new(move |t, i, stop| trickle(t, i, photo_head, Duration::from_secs(2), stop)),
        },
        Attack {
            name: "slow_body_scale",
            threads: scale,
            run: Arc::new(move |t, i, stop| trickle(t, i, photo_head, Duration::from_secs(2), stop)),
        },
        Attack {
            name: "held_connections",
            threads: scale,
            run: Arc::new(|t, i, stop| trickle(t, i, b"G", Duration::from_millis(500), stop)),
        },
        Attack {
            name: "thumbnail_flood",
            threads: 20,
            run: Arc::new(|t, i, stop| {
                let n = t.attempts.load(Ordering::Relaxed) as usize + i;
                let (id, _) = t.panoramas[n % t.panoramas.len()];
                get(t, i, &format!("/v1/panoramas/{id}/image?max_width={}", any_width(n)), stop);
            }),
        },
        Attack {
            name: "window_flood",
            threads: 20,
            run: Arc::new(|t, i, stop| {
                let n = t.attempts.load(Ordering::Relaxed) as usize + i;
                let (id, _) = t.panoramas[n % t.panoramas.len()];
                // Every window and every width of each: a cache keyed on both meets each key once.
                let path = format!("/v1/panoramas/{id}/image?window={}&max_width={}", n % 16, any_width(n));
                get(t, i, &path, stop);
            }),
        },
        Attack {
            name: "stalled_readers",
            threads: scale.min(50),
            run: Arc::new(|t, i, stop| {
                let Ok(mut stream) = t.connect(i, Some(4096)) else {
                    pause(Duration::from_millis(200), stop);
                    return;
                };
                let (id, _) = t.panoramas[0];
                let request = format!("GET /v1/panoramas/{id}/image HTTP/1.1\r\nhost: x\r\n\r\nG");
                if stream.write_all(request.as_bytes()).is_ok() {
                    // Never read; hold the connection a while, then come back with a new one.
                    pause(Duration::from_secs(5), stop);
                }
            }),
        },
    ];
    let head = form_head.clone();
    out.push(Attack {
        name: "endless_part_header",
        threads: 4,
        run: Arc::new(move |t, i, stop| send_body(t, i, &head, &endless_header, stop)),
    });
    let head = form_head;
    out.push(Attack {
        name: "long_part_name",
        threads: 4,
        run: Arc::new(move |t, i, stop| send_body(t, i, &head, &long_name, stop)),
    });
    out.push(Attack {
        name: "png_16bit_rgba_7071px",
        threads: 2,
        run: Arc::new(move |t, i, stop| {
            let head = "POST /v1/localize HTTP/1.1\r\nhost: x\r\ncontent-type: image/png\r\n";
            send_body(t, i, head, &png_bomb, stop);
        }),
    });
    out
}

/// The `n`th attack's `max_width`: every width in 16..=8192 a cache could be keyed on, in turn.
fn any_width(n: usize) -> usize {
    16 + (n * 37) % 8177
}

/// A flat 16-bit RGBA PNG of `width` x `height` (small on the wire, large decoded).
fn sixteen_bit_png(width: u32, height: u32) -> Vec<u8> {
    let image = image::ImageBuffer::<image::Rgba<u16>, Vec<u16>>::from_pixel(width, height, image::Rgba([30000; 4]));
    let mut out = Vec::new();
    let _ = image.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png);
    out
}
