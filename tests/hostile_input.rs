//! Hostile request input (issue 33): a form whose part header never ends costs the server no more
//! CPU than the same bytes as part data and is refused before it is all sent; no error answer
//! quotes more than 64 characters of the client's text; a 16-bit RGBA photo with an EXIF rotation
//! decodes within a byte budget. Each test starts the real `panoloc serve` on loopback.

mod common;

use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::Duration;

use common::server::{ADMIN_TOKEN, Server, base_gallery_copy, multipart, multipart_parts};

const BOUNDARY: &str = "hostile-7d1f";

/// The server's CPU seconds so far (user + system, /proc/PID/stat).
fn cpu_seconds(server: &Server) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{}/stat", server.child.id())).unwrap();
    // Fields after the command name, which is in parentheses and may hold spaces.
    let fields: Vec<&str> = stat.rsplit_once(')').unwrap().1.split_whitespace().collect();
    let ticks: u64 = fields[11].parse::<u64>().unwrap() + fields[12].parse::<u64>().unwrap();
    ticks as f64 / unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64
}

/// The head of a multipart `POST /v1/localize` whose body is `length` bytes.
fn form_head(length: usize) -> String {
    format!(
        "POST /v1/localize HTTP/1.1\r\nhost: x\r\ncontent-type: multipart/form-data; boundary={BOUNDARY}\r\n\
         content-length: {length}\r\n\r\n"
    )
}

/// Status and body of one answer read off `stream` (a content-length body).
fn read_answer(stream: &mut TcpStream) -> (u16, serde_json::Value) {
    let mut buf = Vec::new();
    let mut chunk = [0u8; 8192];
    let head_end = loop {
        if let Some(i) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            break i + 4;
        }
        let n = stream.read(&mut chunk).unwrap_or_else(|e| panic!("reading an answer: {e}"));
        assert!(n > 0, "closed before an answer");
        buf.extend_from_slice(&chunk[..n]);
    };
    let head = String::from_utf8_lossy(&buf[..head_end]).to_ascii_lowercase();
    let length: usize =
        head.lines().find_map(|l| l.strip_prefix("content-length:")).map_or(0, |v| v.trim().parse().unwrap());
    while buf.len() < head_end + length {
        let n = stream.read(&mut chunk).unwrap();
        assert!(n > 0, "closed inside the body");
        buf.extend_from_slice(&chunk[..n]);
    }
    (head[9..12].parse().unwrap(), serde_json::from_slice(&buf[head_end..head_end + length]).unwrap())
}

/// Sends `body` after its head in 4 KiB pieces (stopping if the server closes) and reads the answer.
fn send_in_pieces(server: &Server, body: Vec<u8>) -> (u16, serde_json::Value) {
    let mut stream = TcpStream::connect(server.base.strip_prefix("http://").unwrap()).unwrap();
    stream.set_nodelay(true).unwrap();
    stream.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
    stream.write_all(form_head(body.len()).as_bytes()).unwrap();
    let mut writer = stream.try_clone().unwrap();
    let sender = std::thread::spawn(move || {
        for piece in body.chunks(4096) {
            if writer.write_all(piece).is_err() {
                return;
            }
        }
    });
    let answer = read_answer(&mut stream);
    sender.join().unwrap();
    answer
}

/// 15 MiB: a first part whose header block never ends, or (`as_data`) the same bytes as its data.
fn fifteen_mib_form(as_data: bool) -> Vec<u8> {
    let blank = if as_data { "\r\n" } else { "" };
    let mut body = format!("--{BOUNDARY}\r\ncontent-disposition: form-data; name=\"image\"\r\n{blank}").into_bytes();
    body.resize(15 << 20, b'h');
    body
}

#[test]
fn a_part_header_that_never_ends_is_refused_at_once_for_the_cpu_of_plain_data() {
    let (_dir, gallery) = base_gallery_copy();
    let server = Server::start(&gallery, &["--body-read-timeout-s", "6"], None);

    let before = cpu_seconds(&server);
    let (status, body) = send_in_pieces(&server, fifteen_mib_form(true));
    let control = cpu_seconds(&server) - before;
    assert_eq!(status, 400, "{body}");

    let before = cpu_seconds(&server);
    let (status, body) = send_in_pieces(&server, fifteen_mib_form(false));
    let attack = cpu_seconds(&server) - before;
    assert_eq!((status, body["error"]["code"].as_str()), (400, Some("invalid_multipart")), "{body}");
    println!("server CPU: 15 MiB as part data {control:.2} s, as a part header {attack:.2} s");
    // Before the bound the header cost 22x the data (4.4 s against 0.2 s, release build).
    assert!(attack <= 3.0 * control + 0.5, "the header took {attack:.2} s of CPU, the data {control:.2} s");

    // 64 KiB of a header that never ends, then nothing: the 400 comes while the client still owes
    // the rest of its 15 MiB (before the bound the server waited for it: 408 at the body timeout).
    let mut stream = TcpStream::connect(server.base.strip_prefix("http://").unwrap()).unwrap();
    stream.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    stream.write_all(form_head(15 << 20).as_bytes()).unwrap();
    stream.write_all(&fifteen_mib_form(false)[..64 << 10]).unwrap();
    let (status, body) = read_answer(&mut stream);
    assert_eq!((status, body["error"]["code"].as_str()), (400, Some("invalid_multipart")), "{body}");
    assert!(body["error"]["message"].as_str().unwrap().contains("8192 bytes"), "{body}");
}

/// One request of the table below: what it is, method, path, content type and body, admin token.
type Case = (&'static str, &'static str, String, Option<(String, Vec<u8>)>, Option<&'static str>);

#[test]
fn no_error_quotes_more_than_64_characters_of_the_clients_text() {
    let (_dir, gallery) = base_gallery_copy();
    let server = Server::start(&gallery, &[], Some(ADMIN_TOKEN));
    let mega = "n".repeat(1 << 20);
    // Part names stay under the 8 KiB header bound, so multer's own messages see them.
    let long_name = "n".repeat(8000);
    let long_path = "x".repeat(30_000);
    let jpeg = {
        let mut out = Vec::new();
        image::RgbImage::from_pixel(64, 32, image::Rgb([1, 2, 3]))
            .write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Jpeg)
            .unwrap();
        out
    };
    let form = |parts: &[common::server::Part]| Some(multipart_parts(parts));
    let upload = |captured_at: &str| {
        Some(multipart(&[("lat", "1"), ("lon", "2"), ("captured_at", captured_at)], Some((&jpeg, "image/jpeg"))))
    };
    let unended = {
        let head = format!("--{BOUNDARY}\r\ncontent-disposition: form-data; name=\"{long_name}\"\r\n\r\n");
        let content_type = format!("multipart/form-data; boundary={BOUNDARY}");
        Some((content_type, [head.as_bytes(), b"data without its closing boundary"].concat()))
    };
    let raw = |content_type: &str| Some((content_type.to_string(), jpeg.clone()));
    let admin = Some(ADMIN_TOKEN);
    let cases: Vec<Case> = vec![
        ("a part named with 1 MB", "POST", "/v1/localize".into(), form(&[(&mega, None, None, b"1")]), None),
        ("a part named with 8000 characters, its data unended", "POST", "/v1/localize".into(), unended, None),
        (
            "a file part under a long name",
            "POST",
            "/v1/localize".into(),
            form(&[(&long_name, Some("p.jpg"), None, &jpeg)]),
            None,
        ),
        (
            "a field of a long name, not UTF-8",
            "POST",
            "/v1/localize".into(),
            form(&[(&long_name, None, None, b"\xff\xfe")]),
            None,
        ),
        ("a long content type", "POST", "/v1/localize".into(), raw(&format!("image/{long_path}")), None),
        ("a long number", "POST", format!("/v1/localize?top_n={}", "9".repeat(30_000)), raw("image/jpeg"), None),
        ("a 1 MB captured_at", "POST", "/v1/admin/panoramas".into(), upload(&mega), admin),
        (
            "1 MB after a captured_at's time",
            "POST",
            "/v1/admin/panoramas".into(),
            upload(&format!("2021-07-29T11:16:42+{mega}")),
            admin,
        ),
        ("a long job id", "GET", format!("/v1/admin/jobs/{long_path}"), None, admin),
        ("a long job id, not UTF-8", "GET", format!("/v1/admin/jobs/%FF{long_path}"), None, admin),
        ("a long panorama id to delete", "DELETE", format!("/v1/admin/panoramas/{long_path}"), None, admin),
        ("a long panorama id, not UTF-8", "GET", format!("/v1/panoramas/%FF{long_path}"), None, None),
        ("a long unknown route", "GET", format!("/{long_path}"), None, None),
    ];
    for (what, method, path, body, token) in cases {
        let (content_type, body) = body.unwrap_or_default();
        let content_type = (!content_type.is_empty()).then_some(content_type.as_str());
        let (status, _, answer) = server.request(method, &path, content_type, token, &body);
        let text = String::from_utf8_lossy(&answer);
        assert!((400..500).contains(&status), "{what}: {status} {text:.300}");
        let json: serde_json::Value = serde_json::from_slice(&answer).unwrap_or_else(|_| panic!("{what}: {text:.300}"));
        assert!(json["error"]["code"].is_string(), "{what}: {json}");
        assert!(answer.len() < 1024, "{what}: a {status} of {} bytes: {text:.300}", answer.len());
        println!("{what}: {status}, {} bytes", answer.len());
    }
}

/// `VmRSS` or `VmHWM` of the server, bytes.
fn vm_bytes(server: &Server, key: &str) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{}/status", server.child.id())).unwrap();
    let line = status.lines().find(|l| l.starts_with(key)).unwrap_or_else(|| panic!("no {key}"));
    line.split_whitespace().nth(1).unwrap().parse::<u64>().unwrap() * 1024
}

/// How far the server's peak RSS rose above its RSS while `upload` ran (the peak is reset first).
fn peak_growth(server: &Server, upload: impl FnOnce()) -> u64 {
    std::fs::write(format!("/proc/{}/clear_refs", server.child.id()), "5").expect("resetting VmHWM");
    let before = vm_bytes(server, "VmRSS");
    upload();
    vm_bytes(server, "VmHWM").saturating_sub(before)
}

/// `image` as PNG, with an EXIF orientation when given (an `eXIf` chunk).
fn png(image: &image::DynamicImage, orientation: Option<u16>) -> Vec<u8> {
    use image::ImageEncoder;
    let mut out = Vec::new();
    let mut encoder = image::codecs::png::PngEncoder::new(&mut out);
    if let Some(n) = orientation {
        // Big-endian TIFF header, one IFD entry: Orientation (0x0112), SHORT, 1 value.
        let mut exif = b"MM\0\x2a\0\0\0\x08\0\x01\x01\x12\0\x03\0\0\0\x01".to_vec();
        exif.extend_from_slice(&n.to_be_bytes());
        exif.extend_from_slice(&[0; 6]);
        encoder.set_exif_metadata(exif).unwrap();
    }
    image.write_with_encoder(encoder).unwrap();
    out
}

#[test]
fn a_16_bit_rgba_png_with_an_exif_rotation_decodes_in_the_memory_of_an_8_bit_rgb_one() {
    let (_dir, gallery) = base_gallery_copy();
    let server = Server::start(&gallery, &[], Some(ADMIN_TOKEN));
    // 4096 x 4096, mostly flat: RGB8 is 48 MiB decoded; RGBA16 was 128 MiB, and as much again rotated.
    let side = 4096;
    let dot = |x: u32, y: u32| x.is_multiple_of(512) && y.is_multiple_of(512);
    let rgba16 = image::ImageBuffer::<image::Rgba<u16>, Vec<u16>>::from_fn(side, side, |x, y| {
        if dot(x, y) {
            image::Rgba([60_000, 100, 30_000, 65_535])
        } else {
            image::Rgba([20_000, 40_000, 9_000, 50_000])
        }
    });
    let attack = png(&image::DynamicImage::ImageRgba16(rgba16), Some(6));
    let control = png(
        &image::DynamicImage::ImageRgb8(
            image::DynamicImage::ImageRgba16(image::ImageBuffer::<image::Rgba<u16>, Vec<u16>>::from_fn(
                side,
                side,
                |x, y| image::Rgba([u16::from(dot(x, y)) * 9_000, 1, 2, 3]),
            ))
            .to_rgb8(),
        ),
        None,
    );
    // A square image is decoded whole, then refused as a panorama (not 2:1): the decode is all it costs.
    let upload = |png: &[u8]| {
        let (content_type, body) = multipart(&[("lat", "1"), ("lon", "2")], Some((png, "image/png")));
        let (status, _, answer) =
            server.request("POST", "/v1/admin/panoramas", Some(&content_type), Some(ADMIN_TOKEN), &body);
        let answer: serde_json::Value = serde_json::from_slice(&answer).unwrap();
        assert_eq!((status, answer["error"]["code"].as_str()), (400, Some("invalid_panorama")), "{answer}");
    };
    let control_growth = peak_growth(&server, || upload(&control));
    let attack_growth = peak_growth(&server, || upload(&attack));
    let mib = |b: u64| b as f64 / f64::from(1 << 20);
    println!(
        "peak RSS growth: 8-bit RGB PNG ({} KB) {:.0} MiB, 16-bit RGBA orientation 6 ({} KB) {:.0} MiB",
        control.len() / 1000,
        mib(control_growth),
        attack.len() / 1000,
        mib(attack_growth)
    );
    assert!(control_growth > 24 << 20, "the control's decode did not show: {:.0} MiB", mib(control_growth));
    assert!(
        attack_growth <= 4 * control_growth,
        "16-bit RGBA rotated: {:.0} MiB, 8-bit RGB: {:.0} MiB",
        mib(attack_growth),
        mib(control_growth)
    );
}
