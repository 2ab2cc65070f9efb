//! Clients that mean harm (issue 33), from many source addresses on loopback (127.0.0.2 and up),
//! against the real `panoloc serve`: bodies trickled at the scale of the connection limit, every
//! connection held open, and readers that never read. Each attack runs for seconds; the honest
//! client's answers, the server's open descriptors and its RSS are what is asserted.

mod common;

use std::io::{Read, Write};
use std::net::{Ipv4Addr, SocketAddr, TcpStream};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use common::server::{Server, base_gallery_copy, rendered_view};
use socket2::{Domain, Socket, Type};

fn server_addr(server: &Server) -> SocketAddr {
    server.base.strip_prefix("http://").unwrap().parse().unwrap()
}

/// A connection from `127.0.0.{host}`, with a small receive buffer when `rcvbuf` is given.
fn connect_from(server: SocketAddr, host: u8, rcvbuf: Option<usize>) -> std::io::Result<TcpStream> {
    let socket = Socket::new(Domain::IPV4, Type::STREAM, None)?;
    if let Some(bytes) = rcvbuf {
        socket.set_recv_buffer_size(bytes)?;
    }
    socket.bind(&SocketAddr::from((Ipv4Addr::new(127, 0, 0, host), 0)).into())?;
    socket.connect_timeout(&server.into(), Duration::from_secs(5))?;
    let stream: TcpStream = socket.into();
    stream.set_read_timeout(Some(Duration::from_secs(15)))?;
    Ok(stream)
}

fn pid_status(server: &Server, field: &str) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{}/status", server.child.id())).unwrap();
    let line = status.lines().find(|l| l.starts_with(field)).unwrap();
    line.split_whitespace().nth(1).unwrap().parse().unwrap()
}

fn open_descriptors(server: &Server) -> usize {
    std::fs::read_dir(format!("/proc/{}/fd", server.child.id())).unwrap().count()
}

/// Threads that each run `attack` from their own address until stopped.
struct Attackers {
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
}

impl Attackers {
    fn start(count: usize, attack: impl Fn(u8, &AtomicBool) + Send + Sync + 'static) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let attack = Arc::new(attack);
        let threads = (0..count)
            .map(|i| {
                let (stop, attack) = (Arc::clone(&stop), Arc::clone(&attack));
                std::thread::spawn(move || {
                    while !stop.load(Ordering::SeqCst) {
                        attack(2 + (i % 240) as u8, &stop);
                    }
                })
            })
            .collect();
        Self { stop, threads }
    }

    fn stop(self) {
        self.stop.store(true, Ordering::SeqCst);
        for thread in self.threads {
            thread.join().unwrap();
        }
    }
}

/// A photo upload whose body comes a byte every `gap`, reconnecting once the server cuts it.
fn trickle_body(server: SocketAddr, host: u8, gap: Duration, stop: &AtomicBool) {
    let Ok(mut stream) = connect_from(server, host, None) else {
        std::thread::sleep(Duration::from_millis(100));
        return;
    };
    let head = "POST /v1/localize HTTP/1.1\r\nhost: x\r\ncontent-type: image/jpeg\r\ncontent-length: 1000000\r\n\r\n";
    if stream.write_all(head.as_bytes()).is_err() {
        return;
    }
    while !stop.load(Ordering::SeqCst) && stream.write_all(b"\xFF").is_ok() {
        std::thread::sleep(gap);
    }
}

/// Honest localize requests, one after another: their statuses.
/// `count` photos, each on a new connection as a new phone would come (the test server's own
/// client keeps its connection from the readiness poll, which would hold a slot from before the attack).
fn honest_localizes(server: &Server, photo: &[u8], count: usize) -> Vec<u16> {
    let head = format!(
        "POST /v1/localize HTTP/1.1\r\nhost: x\r\ncontent-type: image/jpeg\r\ncontent-length: {}\r\nconnection: close\r\n\r\n",
        photo.len()
    );
    (0..count).map(|_| fresh_status(server, &[head.as_bytes(), photo].concat())).collect()
}

/// The status of `request` sent on a new connection from 127.0.0.1 (0 when the connection fails).
fn fresh_status(server: &Server, request: &[u8]) -> u16 {
    status_from(server_addr(server), 1, request)
}

/// The status of `request` sent on a new connection from `127.0.0.{host}` (0 when it fails).
fn status_from(server: SocketAddr, host: u8, request: &[u8]) -> u16 {
    let answer = || -> std::io::Result<u16> {
        let mut stream = connect_from(server, host, None)?;
        stream.write_all(request)?;
        let mut answer = Vec::new();
        stream.read_to_end(&mut answer)?;
        Ok(String::from_utf8_lossy(answer.get(9..12).unwrap_or_default()).parse().unwrap_or(0))
    };
    answer().unwrap_or(0)
}

#[test]
fn trickled_bodies_from_many_addresses_hold_no_place_and_are_cut() {
    let (_dir, gallery) = base_gallery_copy();
    let flags = ["--encode-workers", "1", "--queue-depth", "4", "--max-connections", "200"];
    let server = Server::start(&gallery, &flags, None);
    let photo = rendered_view(&common::geovisio_panoramas()[0], 30.0);
    assert_eq!(honest_localizes(&server, &photo, 1), [200], "unloaded");
    let rss_before = pid_status(&server, "VmRSS:");

    // 60 addresses trickle photo bodies (a byte every 2 s), more than the pool has places.
    let addr = server_addr(&server);
    let attackers = Attackers::start(60, move |host, stop| trickle_body(addr, host, Duration::from_secs(2), stop));
    std::thread::sleep(Duration::from_secs(1));
    // One more trickler from its own address, to read what the server answers it.
    let mut observed = connect_from(addr, 250, None).unwrap();
    observed
        .write_all(
            b"POST /v1/localize HTTP/1.1\r\nhost: x\r\ncontent-type: image/jpeg\r\ncontent-length: 1000000\r\n\r\n\xFF",
        )
        .unwrap();
    let statuses = honest_localizes(&server, &photo, 12);
    let started = Instant::now();
    let mut answer = String::new();
    let _ = observed.read_to_string(&mut answer);
    let rss_during = pid_status(&server, "VmRSS:");
    attackers.stop();

    assert!(statuses.iter().all(|&s| s == 200), "honest photos beside 60 trickled bodies: {statuses:?}");
    assert!(answer.starts_with("HTTP/1.1 408"), "the trickled body's answer: {answer:?}");
    assert!(answer.contains("body_too_slow"), "{answer}");
    // The grace is 5 s from its head; the honest requests took part of it.
    assert!(started.elapsed() < Duration::from_secs(8), "cut {:?} after the honest requests", started.elapsed());
    // 61 bodies of a few bytes each: the server holds their connections, not their declared megabyte.
    let grown_mb = rss_during.saturating_sub(rss_before) / 1024;
    assert!(grown_mb < 100, "RSS grew {grown_mb} MB under the trickle");
}

#[test]
fn connections_held_open_at_the_limit_make_room_for_new_clients() {
    let (_dir, gallery) = base_gallery_copy();
    let flags = ["--max-connections", "40", "--header-read-timeout-s", "30", "--idle-timeout-s", "30"];
    let server = Server::start(&gallery, &flags, None);
    let photo = rendered_view(&common::geovisio_panoramas()[0], 30.0);

    // 40 addresses hold every connection, each sending its head a byte every 500 ms.
    let held = Arc::new(AtomicUsize::new(0));
    let attackers = {
        let (addr, held) = (server_addr(&server), Arc::clone(&held));
        Attackers::start(40, move |host, stop| {
            let Ok(mut stream) = connect_from(addr, host, None) else {
                std::thread::sleep(Duration::from_millis(100));
                return;
            };
            held.fetch_add(1, Ordering::SeqCst);
            while !stop.load(Ordering::SeqCst) && stream.write_all(b"G").is_ok() {
                std::thread::sleep(Duration::from_millis(500));
            }
        })
    };
    common::server::eventually(Duration::from_secs(10), "the attackers hold every connection", || {
        held.load(Ordering::SeqCst) >= 40
    });
    std::thread::sleep(Duration::from_millis(1500));
    let statuses = honest_localizes(&server, &photo, 10);
    let health = (0..10)
        .map(|_| fresh_status(&server, b"GET /healthz HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n"))
        .collect::<Vec<_>>();
    attackers.stop();
    assert!(statuses.iter().all(|&s| s == 200), "honest photos with every connection held: {statuses:?}");
    assert!(health.iter().all(|&s| s == 200), "/healthz with every connection held: {health:?}");
}

#[test]
fn readers_that_never_read_are_cut_by_the_idle_timeout() {
    let (_dir, gallery) = base_gallery_copy();
    let flags = ["--max-connections", "100", "--idle-timeout-s", "1"];
    let server = Server::start(&gallery, &flags, None);
    let (_, list) = server.json("/v1/panoramas");
    let largest = list["panoramas"]
        .as_array()
        .unwrap()
        .iter()
        .max_by_key(|p| p["width"].as_u64().unwrap() * p["height"].as_u64().unwrap())
        .unwrap()["id"]
        .as_i64()
        .unwrap();
    let baseline = open_descriptors(&server);

    // 30 addresses ask for the largest image eight times over, pipelined, read nothing, and send
    // one more byte after the requests: far more than the socket buffers hold.
    let request = format!("GET /v1/panoramas/{largest}/image HTTP/1.1\r\nhost: x\r\n\r\n").repeat(8) + "G";
    let readers: Vec<TcpStream> = (0..30)
        .map(|i| {
            let mut stream = connect_from(server_addr(&server), 2 + i, Some(4096)).unwrap();
            stream.write_all(request.as_bytes()).unwrap();
            stream
        })
        .collect();
    std::thread::sleep(Duration::from_millis(300));
    let holding = open_descriptors(&server);
    assert!(holding >= baseline + 25, "the readers' connections are open: {holding} against {baseline}");
    // A stalled write waits at most the idle timeout (1 s); the descriptors come back.
    let took = common::server::eventually(Duration::from_secs(8), "the stalled readers are cut", || {
        open_descriptors(&server) <= baseline + 2
    });
    assert!(took < Duration::from_secs(6), "cut after {took:?}");
    drop(readers);
    assert_eq!(server.get("/healthz").unwrap().0, 200);
}

#[test]
fn a_reader_slower_than_the_send_rate_is_cut() {
    let (_dir, gallery) = base_gallery_copy();
    // The idle timeout (a write stalled that long is cut) is far off: the pace alone must cut it.
    let flags = ["--idle-timeout-s", "30", "--min-send-rate-kib", "256"];
    let server = Server::start(&gallery, &flags, None);
    let baseline = open_descriptors(&server);
    let request = "GET /v1/panoramas/1/image HTTP/1.1\r\nhost: x\r\n\r\n".repeat(8);
    let mut stream = connect_from(server_addr(&server), 7, Some(4096)).unwrap();
    stream.write_all(request.as_bytes()).unwrap();
    // 4 KiB every 200 ms: never stalled for the idle timeout, yet 20 KiB/s against 256.
    let start = Instant::now();
    let mut chunk = [0u8; 4096];
    let mut cut = None;
    while start.elapsed() < Duration::from_secs(25) {
        std::thread::sleep(Duration::from_millis(200));
        if open_descriptors(&server) <= baseline {
            cut = Some(start.elapsed());
            break;
        }
        let _ = stream.read(&mut chunk);
    }
    let cut = cut.expect("a reader at 20 KiB/s was never cut");
    // The pace is measured over 10 s windows once the server waits on the reader.
    assert!(cut > Duration::from_secs(5) && cut < Duration::from_secs(22), "cut after {cut:?}");
}

/// A flat 16-bit RGBA PNG: a few hundred KB on the wire, 8 bytes a pixel to decode.
fn sixteen_bit_png(side: u32) -> Vec<u8> {
    let image = image::ImageBuffer::<image::Rgba<u16>, Vec<u16>>::from_pixel(side, side, image::Rgba([30_000; 4]));
    let mut out = Vec::new();
    image::DynamicImage::ImageRgba16(image)
        .write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
        .unwrap();
    out
}

/// The status of a photo posted raw from `127.0.0.{host}` (0 when the connection fails).
fn post_photo_from(server: SocketAddr, host: u8, content_type: &str, photo: &[u8]) -> u16 {
    let head = format!(
        "POST /v1/localize HTTP/1.1\r\nhost: x\r\ncontent-type: {content_type}\r\ncontent-length: {}\r\nconnection: close\r\n\r\n",
        photo.len()
    );
    status_from(server, host, &[head.as_bytes(), photo].concat())
}

#[test]
fn photos_costly_to_decode_run_on_their_own_lane_and_never_shed_honest_photos() {
    let (_dir, gallery) = base_gallery_copy();
    let server = Server::start(&gallery, &["--encode-workers", "1"], None);
    let photo = rendered_view(&common::geovisio_panoramas()[0], 30.0);
    assert_eq!(honest_localizes(&server, &photo, 1), [200], "unloaded");

    // 4 addresses post valid 5000 x 5000 16-bit RGBA photos back to back: 200 MB of samples each
    // (under the 50 Mpx budget), far more decoding than an honest photo's whole answer.
    let bomb = Arc::new(sixteen_bit_png(5000));
    let seen = Arc::new(std::sync::Mutex::new(Vec::new()));
    let attackers = {
        let (addr, bomb, seen) = (server_addr(&server), Arc::clone(&bomb), Arc::clone(&seen));
        Attackers::start(4, move |host, _| {
            let status = post_photo_from(addr, host, "image/png", &bomb);
            seen.lock().unwrap().push(status);
        })
    };
    common::server::eventually(Duration::from_secs(60), "a heavy photo is answered", || {
        seen.lock().unwrap().contains(&200)
    });
    let statuses = honest_localizes(&server, &photo, 12);
    attackers.stop();
    let seen = seen.lock().unwrap().clone();

    assert!(statuses.iter().all(|&s| s == 200), "honest photos beside a flood of heavy ones: {statuses:?}");
    // The heavy photos are served one at a time with one waiting, the rest refused on their lane.
    assert!(seen.contains(&200), "no heavy photo was answered: {seen:?}");
    assert!(seen.contains(&503), "four clients never filled the heavy lane's two places: {seen:?}");
    assert!(seen.iter().all(|&s| s == 200 || s == 503), "{seen:?}");
}

/// The niceness of each of the server's threads named `name` (`/proc/PID/task/*/stat`, field 19).
fn thread_niceness(server: &Server, name: &str) -> Vec<i64> {
    let tasks = std::fs::read_dir(format!("/proc/{}/task", server.child.id())).unwrap();
    tasks
        .filter_map(|task| {
            let dir = task.ok()?.path();
            (std::fs::read_to_string(dir.join("comm")).ok()?.trim() == name).then_some(())?;
            let stat = std::fs::read_to_string(dir.join("stat")).ok()?;
            stat.rsplit_once(')')?.1.split_whitespace().nth(16)?.parse().ok()
        })
        .collect()
}

#[test]
fn request_handling_runs_below_the_priority_of_admitted_photos() {
    let (_dir, gallery) = base_gallery_copy();
    let server = Server::start(&gallery, &[], None);
    let encode = thread_niceness(&server, "panoloc-encode-");
    let runtime = thread_niceness(&server, "tokio-rt-worker");
    assert_eq!(encode.len(), 1, "one encode thread: {encode:?}");
    assert!(runtime.len() >= 2, "the runtime's threads: {runtime:?}");
    // Under a flood of cheap requests the photos already admitted keep most of the CPU.
    let want = (encode[0] + panoloc::api::RUNTIME_NICENESS as i64).min(19);
    assert!(runtime.iter().all(|&n| n == want), "runtime threads at {runtime:?}, the encode thread at {encode:?}");
    // The compute pool the encoder fans out to has the encode thread's priority, not the runtime's.
    let compute = thread_niceness(&server, "candle-bp-0");
    assert!(compute.iter().all(|&n| n == encode[0]), "candle's pool at {compute:?}, the encode thread at {encode:?}");
}
