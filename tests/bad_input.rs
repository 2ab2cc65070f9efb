//! Hostile and odd input (issue 17), beyond what `tests/api.rs` (empty, truncated, text, a PNG
//! bomb header, too many bytes, a wrong content type, HEIC) and `tests/http_limits.rs` (tiny
//! images, ids that are not UTF-8, the HTTP layer's own errors) send: other formats, pixel formats,
//! extreme shapes, odd EXIF, bad numbers in every field, forms of thousands of parts, and ids with
//! path separators and unicode. Each is a clean answer (a 4xx JSON error, or 200 where the image is
//! fine), and the server keeps serving.

mod common;

use std::io::Cursor;

use common::server::{ADMIN_TOKEN, Part, Server, base_gallery_copy, multipart, multipart_parts, rendered_view};
use image::{DynamicImage, ImageFormat};
use panoloc::photo_exif::jpeg_with_orientation;
use serde_json::Value;

fn encode(image: DynamicImage, format: ImageFormat) -> Vec<u8> {
    let mut out = Vec::new();
    image.write_to(&mut Cursor::new(&mut out), format).unwrap();
    out
}

/// Status and body of a raw-body localize; panics unless the body is JSON.
fn localize_raw(server: &Server, content_type: &str, bytes: &[u8]) -> (u16, Value) {
    let (status, _, body) = server.request("POST", "/v1/localize", Some(content_type), None, bytes);
    (status, json(&body))
}

fn json(body: &[u8]) -> Value {
    serde_json::from_slice(body).unwrap_or_else(|_| panic!("not JSON: {}", String::from_utf8_lossy(body)))
}

/// A clean refusal: a 4xx with the JSON error's code and message.
fn assert_clean_4xx(what: &str, status: u16, body: &Value) {
    assert!((400..500).contains(&status), "{what}: {status} {body}");
    assert!(body["error"]["code"].is_string() && body["error"]["message"].is_string(), "{what}: {body}");
}

#[test]
fn other_formats_pixel_formats_and_shapes_get_clean_answers() {
    let (_dir, gallery) = base_gallery_copy();
    let server = Server::start(&gallery, &[], None);
    let good = rendered_view(&common::geovisio_panoramas()[0], 30.0);
    let photo = image::load_from_memory(&good).unwrap();

    // Formats panoloc does not take: refused (415 when declared, 400 when sent as a JPEG).
    // Hand-made, as the image crate is built without these encoders: a 1x1 GIF89a, a TIFF header
    // with an empty directory, and a 2x2 24-bit BMP.
    let gif = b"GIF89a\x01\x00\x01\x00\x80\x00\x00\xff\xff\xff\x00\x00\x00!\xf9\x04\x01\x00\x00\x00\x00,\x00\x00\x00\x00\x01\x00\x01\x00\x00\x02\x02D\x01\x00;".to_vec();
    let tiff = b"II*\x00\x08\x00\x00\x00\x00\x00\x00\x00\x00\x00".to_vec();
    let bmp = {
        let mut b = b"BM".to_vec();
        b.extend_from_slice(&(54u32 + 16).to_le_bytes());
        b.extend_from_slice(&[0, 0, 0, 0]);
        b.extend_from_slice(&54u32.to_le_bytes());
        b.extend_from_slice(&40u32.to_le_bytes());
        b.extend_from_slice(&2i32.to_le_bytes());
        b.extend_from_slice(&2i32.to_le_bytes());
        b.extend_from_slice(&1u16.to_le_bytes());
        b.extend_from_slice(&24u16.to_le_bytes());
        b.extend_from_slice(&[0; 24]);
        b.extend_from_slice(&[0xFF; 16]);
        b
    };
    let svg = br#"<svg xmlns="http://www.w3.org/2000/svg" width="9000" height="9000"><rect width="100%" height="100%"/></svg>"#;
    let html = b"<!doctype html><html><body><script>alert(1)</script></body></html>";
    let refused: [(&str, &[u8], &str); 5] = [
        ("GIF", &gif, "image/gif"),
        ("TIFF", &tiff, "image/tiff"),
        ("BMP", &bmp, "image/bmp"),
        ("SVG", svg, "image/svg+xml"),
        ("HTML", html, "text/html"),
    ];
    for (name, bytes, declared) in refused {
        let (status, body) = localize_raw(&server, declared, bytes);
        assert_eq!((status, body["error"]["code"].as_str()), (415, Some("unsupported_media_type")), "{name}: {body}");
        let (status, body) = localize_raw(&server, "image/jpeg", bytes);
        assert_eq!((status, body["error"]["code"].as_str()), (400, Some("invalid_image")), "{name} as JPEG: {body}");
        let (ct, form) = multipart(&[], Some((bytes, declared)));
        let (status, _, body) = server.request("POST", "/v1/localize", Some(&ct), None, &form);
        assert_clean_4xx(&format!("{name} in a form"), status, &json(&body));
    }

    // JPEGs cut at every kind of place: inside the header, before the scan, without the end marker.
    for cut in [1, 2, 3, 20, 200, good.len() - 2] {
        let (status, body) = localize_raw(&server, "image/jpeg", &good[..cut]);
        // Even one missing only its end marker: the decoder refuses a scan it cannot know is whole.
        assert_eq!((status, body["error"]["code"].as_str()), (400, Some("invalid_image")), "cut at {cut}: {body}");
    }

    // Pixel formats a phone or an editor may write: all localized.
    let pixel_formats: Vec<(&str, Vec<u8>, &str)> = vec![
        ("16-bit RGB PNG", encode(DynamicImage::ImageRgb16(photo.to_rgb16()), ImageFormat::Png), "image/png"),
        ("16-bit grey PNG", encode(DynamicImage::ImageLuma16(photo.to_luma16()), ImageFormat::Png), "image/png"),
        ("grey PNG", encode(DynamicImage::ImageLuma8(photo.to_luma8()), ImageFormat::Png), "image/png"),
        ("grey + alpha PNG", encode(DynamicImage::ImageLumaA8(photo.to_luma_alpha8()), ImageFormat::Png), "image/png"),
        ("RGBA PNG", encode(DynamicImage::ImageRgba8(photo.to_rgba8()), ImageFormat::Png), "image/png"),
        ("grey JPEG", encode(DynamicImage::ImageLuma8(photo.to_luma8()), ImageFormat::Jpeg), "image/jpeg"),
    ];
    for (name, bytes, declared) in &pixel_formats {
        let (status, body) = localize_raw(&server, declared, bytes);
        assert_eq!(status, 200, "{name}: {body}");
    }

    // Extreme shapes: a 20000x20 strip is too thin; 20000x40 is a (strange) photo.
    let strip = |h: u32| {
        encode(DynamicImage::ImageLuma8(image::GrayImage::from_pixel(20000, h, image::Luma([128]))), ImageFormat::Png)
    };
    let (status, body) = localize_raw(&server, "image/png", &strip(20));
    assert_eq!((status, body["error"]["code"].as_str()), (400, Some("image_too_small")), "{body}");
    let (status, body) = localize_raw(&server, "image/png", &strip(40));
    assert_eq!(status, 200, "{body}");

    // EXIF orientations that do not exist (0, 9, 65535) are ignored, not trusted.
    for value in [0, 9, 65535] {
        let (status, body) = localize_raw(&server, "image/jpeg", &jpeg_with_orientation(&good, value).unwrap());
        assert_eq!(status, 200, "orientation {value}: {body}");
        assert_eq!(body["photo"]["width"], 640, "orientation {value}: {body}");
    }
    // geovisio's own odd photos: broken EXIF, a focal length of zero, no EXIF at all.
    for name in ["invalid_exif.jpg", "focal_zero.jpg", "e1_without_exif.jpg"] {
        let bytes = std::fs::read(common::geovisio(name)).unwrap();
        let (status, body) = localize_raw(&server, "image/jpeg", &bytes);
        assert_eq!(status, 200, "{name}: {body}");
    }

    let (status, body) = localize_raw(&server, "image/jpeg", &good);
    assert_eq!(status, 200, "{body}");
    assert_eq!(server.json("/healthz").0, 200);
}

/// `rgb` as CMYK (K from the brightest channel), the naive inverse of decoding's
/// R = (255 - C)(255 - K) / 255.
fn cmyk_of(rgb: &image::RgbImage) -> Vec<u8> {
    rgb.pixels()
        .flat_map(|p| {
            let max = *p.0.iter().max().unwrap() as u32;
            if max == 0 {
                return [0, 0, 0, 255];
            }
            let ink = |v: u8| (255 - (v as u32 * 255 + max / 2) / max) as u8;
            [ink(p.0[0]), ink(p.0[1]), ink(p.0[2]), (255 - max) as u8]
        })
        .collect()
}

/// `rgb` as a CMYK JPEG (Adobe APP14, transform 0) or an Adobe YCCK one (transform 2).
fn cmyk_jpeg(rgb: &image::RgbImage, color: jpeg_encoder::ColorType) -> Vec<u8> {
    let mut out = Vec::new();
    let (w, h) = (rgb.width() as u16, rgb.height() as u16);
    jpeg_encoder::Encoder::new(&mut out, 95).encode(&cmyk_of(rgb), w, h, color).unwrap();
    assert_eq!(&out[..2], [0xFF, 0xD8]);
    out
}

/// Mean absolute difference per channel of two images of one size.
fn mean_abs_diff(a: &image::RgbImage, b: &image::RgbImage) -> f64 {
    assert_eq!(a.dimensions(), b.dimensions());
    let sum: u64 = a.as_raw().iter().zip(b.as_raw()).map(|(x, y)| u64::from(x.abs_diff(*y))).sum();
    sum as f64 / a.as_raw().len() as f64
}

const CMYK_KINDS: [(&str, jpeg_encoder::ColorType); 2] =
    [("CMYK", jpeg_encoder::ColorType::Cmyk), ("Adobe YCCK", jpeg_encoder::ColorType::CmykAsYcck)];

/// CMYK and Adobe YCCK JPEGs (print workflows, some scanners) decode to their RGB colours, both as
/// a localize photo and as a panorama upload; none is refused.
#[test]
fn cmyk_and_ycck_jpegs_decode_to_their_colours() {
    use panoloc::encoder::preprocess::decode_image;
    // A known colour: C 0, M 110, Y 190, K 25 is RGB (230, 131, 59).
    let orange = image::RgbImage::from_pixel(64, 48, image::Rgb([230, 131, 59]));
    for (name, color) in CMYK_KINDS {
        let jpeg = cmyk_jpeg(&orange, color);
        assert_eq!(&cmyk_of(&orange)[..4], [0, 110, 190, 25]);
        let decoded = decode_image(&jpeg, 1 << 24).unwrap_or_else(|e| panic!("{name}: {e:#}"));
        assert_eq!(decoded.dimensions(), (64, 48), "{name}");
        for p in decoded.pixels() {
            let off = p.0.iter().zip([230u8, 131, 59]).map(|(a, b)| a.abs_diff(b)).max().unwrap();
            assert!(off <= 4, "{name}: decoded {p:?}, not (230, 131, 59)");
        }
    }

    let (_dir, gallery) = base_gallery_copy();
    let server = Server::start(&gallery, &[], Some(ADMIN_TOKEN));
    let good = rendered_view(&common::geovisio_panoramas()[0], 30.0);
    let photo = image::load_from_memory(&good).unwrap().to_rgb8();
    let (status, rgb_answer) = localize_raw(&server, "image/jpeg", &good);
    assert_eq!(status, 200, "{rgb_answer}");
    let top = |answer: &Value| answer["results"][0]["panorama_id"].as_i64();
    for (name, color) in CMYK_KINDS {
        let jpeg = cmyk_jpeg(&photo, color);
        let decoded = decode_image(&jpeg, 1 << 24).unwrap();
        let diff = mean_abs_diff(&decoded, &photo);
        assert!(diff < 3.0, "{name} photo decodes {diff:.1} levels off its RGB");
        let (status, answer) = localize_raw(&server, "image/jpeg", &jpeg);
        assert_eq!(status, 200, "{name}: {answer}");
        assert_eq!(top(&answer), top(&rgb_answer), "{name}: {answer}");
        let (ct, form) = multipart(&[], Some((&jpeg, "image/jpeg")));
        let (status, _, body) = server.request("POST", "/v1/localize", Some(&ct), None, &form);
        assert_eq!(status, 200, "{name} in a form: {}", String::from_utf8_lossy(&body));
    }

    // A CMYK panorama upload is indexed, served back in its colours, and found by a view of it.
    let pano5 = common::geovisio_panoramas()[4].clone();
    let rgb_pano = panoloc::encoder::preprocess::open_image(&pano5, 1 << 30).unwrap();
    let jpeg = cmyk_jpeg(&rgb_pano, jpeg_encoder::ColorType::Cmyk);
    let (ct, body) = multipart(&[("lat", "48.8583"), ("lon", "2.2945")], Some((&jpeg, "image/jpeg")));
    let (status, _, reply) = server.request("POST", "/v1/admin/panoramas", Some(&ct), Some(ADMIN_TOKEN), &body);
    let job = json(&reply);
    assert_eq!(status, 202, "{job}");
    let id = job["panorama_id"].as_i64().unwrap();
    let start = std::time::Instant::now();
    let done = loop {
        let (status, _, body) = server.request("GET", job["job_url"].as_str().unwrap(), None, Some(ADMIN_TOKEN), b"");
        let state = json(&body);
        if status != 200 || state["state"] != "queued" {
            break state;
        }
        assert!(start.elapsed().as_secs() < 300, "CMYK panorama {id} not indexed: {state}");
        std::thread::sleep(std::time::Duration::from_millis(250));
    };
    assert_eq!(done["state"], "done", "{done}");
    let (status, _, served) = server.get(&format!("/v1/panoramas/{id}/image?max_width=512")).unwrap();
    assert_eq!(status, 200);
    let served = image::load_from_memory(&served).unwrap().to_rgb8();
    let expected = image::imageops::resize(&rgb_pano, served.width(), served.height(), image::imageops::Triangle);
    let diff = mean_abs_diff(&served, &expected);
    assert!(diff < 6.0, "the CMYK panorama is served {diff:.1} levels off its RGB");
    let (status, answer) = localize_raw(&server, "image/jpeg", &rendered_view(&pano5, 30.0));
    assert_eq!((status, top(&answer)), (200, Some(id)), "{answer}");
}

#[test]
fn bad_numbers_huge_forms_and_odd_ids_get_clean_errors() {
    let (_dir, gallery) = base_gallery_copy();
    let server = Server::start(&gallery, &[], Some(ADMIN_TOKEN));
    let good = rendered_view(&common::geovisio_panoramas()[0], 30.0);
    let localize = |fields: &[(&str, &str)]| {
        let (ct, body) = multipart(fields, Some((&good, "image/jpeg")));
        let (status, _, body) = server.request("POST", "/v1/localize", Some(&ct), None, &body);
        (status, json(&body))
    };
    let nines = "9".repeat(400);
    let bad_numbers = ["NaN", "nan", "inf", "-inf", "1e400", "abc", "0x10", "5,5", "１", nines.as_str()];
    let prior = [("lat", "45"), ("lon", "4"), ("radius_m", "100")];
    for bad in bad_numbers {
        let (status, body) = localize(&[("top_n", bad)]);
        assert_eq!((status, body["error"]["code"].as_str()), (400, Some("invalid_field")), "top_n={bad}: {body}");
        for i in 0..3 {
            let mut fields = prior.to_vec();
            fields[i].1 = bad;
            let (status, body) = localize(&fields);
            assert_eq!((status, body["error"]["code"].as_str()), (400, Some("invalid_field")), "{fields:?}: {body}");
        }
    }
    for fields in [
        vec![("top_n", "-1")],
        vec![("top_n", "51")],
        vec![("top_n", "2.5")],
        vec![("lat", "90.0001"), ("lon", "0"), ("radius_m", "10")],
        vec![("lat", "0"), ("lon", "-180.5"), ("radius_m", "10")],
        vec![("lat", "0"), ("lon", "0"), ("radius_m", "0")],
        vec![("lat", "0"), ("lon", "0"), ("radius_m", "-5")],
    ] {
        let (status, body) = localize(&fields);
        assert_eq!((status, body["error"]["code"].as_str()), (400, Some("invalid_field")), "{fields:?}: {body}");
    }
    // The same in the query string of a raw body.
    let (status, _, body) = server.request("POST", "/v1/localize?top_n=NaN", Some("image/jpeg"), None, &good);
    assert_eq!(status, 400, "{}", String::from_utf8_lossy(&body));

    // Admin fields: checked before the image is decoded.
    let tiny = encode(DynamicImage::ImageRgb8(image::RgbImage::new(8, 8)), ImageFormat::Jpeg);
    let admin = |fields: &[(&str, &str)]| {
        let (ct, body) = multipart(fields, Some((&tiny, "image/jpeg")));
        let (status, _, body) = server.request("POST", "/v1/admin/panoramas", Some(&ct), Some(ADMIN_TOKEN), &body);
        (status, json(&body))
    };
    for bad in bad_numbers.iter().chain(&["91", "-200"]) {
        for (i, name) in ["lat", "lon", "heading_deg"].iter().enumerate() {
            if (i == 2 && (*bad == "91" || *bad == "-200")) || (i == 1 && *bad == "91") {
                continue; // a valid longitude; any finite heading is taken (modulo 360)
            }
            let mut fields = vec![("lat", "1"), ("lon", "2"), ("heading_deg", "3")];
            fields[i].1 = *bad;
            let (status, body) = admin(&fields);
            assert_eq!((status, body["error"]["code"].as_str()), (400, Some("invalid_field")), "{name}={bad}: {body}");
        }
    }
    let (status, body) = admin(&[("lat", "1"), ("lon", "2"), ("captured_at", "2024-13-45T99:99:99Z")]);
    assert_eq!((status, body["error"]["code"].as_str()), (400, Some("invalid_field")), "{body}");

    // Read routes: bad numbers in the path and the query.
    for path in [
        "/v1/panoramas?bbox=NaN,0,1,1",
        "/v1/panoramas?bbox=0,0,1",
        "/v1/panoramas?bbox=a,b,c,d",
        "/v1/panoramas?limit=-1",
        "/v1/panoramas?limit=NaN",
        "/v1/panoramas?limit=99999999999999999999",
        "/v1/panoramas/1/image?window=-1",
        "/v1/panoramas/1/image?window=NaN",
        "/v1/panoramas/1/image?max_width=0",
        "/v1/panoramas/1/image?max_width=1e9",
    ] {
        let (status, _, body) = server.get(path).unwrap();
        assert_clean_4xx(path, status, &json(&body));
    }
    // Ids with path separators, unicode, NUL, overflow: never a path, always a clean 4xx.
    for id in [
        "..%2F..%2Fetc%2Fpasswd",
        "..",
        "%2e%2e",
        "%E2%98%83",
        "1%00",
        "-1",
        "99999999999999999999999",
        "1e3",
        "%5C..%5Cwin.ini",
    ] {
        for path in [format!("/v1/panoramas/{id}"), format!("/v1/panoramas/{id}/image")] {
            let (status, _, body) = server.get(&path).unwrap();
            assert_clean_4xx(&path, status, &json(&body));
        }
        let (status, _, body) = server.request("GET", &format!("/v1/admin/jobs/{id}"), None, Some(ADMIN_TOKEN), b"");
        assert_clean_4xx(id, status, &json(&body));
        let (status, _, body) =
            server.request("DELETE", &format!("/v1/admin/panoramas/{id}"), None, Some(ADMIN_TOKEN), b"");
        assert_clean_4xx(id, status, &json(&body));
    }

    // Forms of thousands of parts are refused; a huge field that is no number is a bad field.
    let many: Vec<(String, Vec<u8>)> = (0..5000).map(|i| (format!("f{i}"), b"1".to_vec())).collect();
    let mut parts: Vec<Part> = many.iter().map(|(n, v)| (n.as_str(), None, None, v.as_slice())).collect();
    parts.push(("image", Some("p.jpg"), Some("image/jpeg"), &good));
    let (ct, form) = multipart_parts(&parts);
    let (status, _, body) = server.request("POST", "/v1/localize", Some(&ct), None, &form);
    let body = json(&body);
    assert_eq!((status, body["error"]["code"].as_str()), (400, Some("invalid_multipart")), "{body}");
    let digits = "7".repeat(4 << 20);
    let (status, body) = localize(&[("top_n", &digits)]);
    assert_eq!((status, body["error"]["code"].as_str()), (400, Some("invalid_field")));
    assert!(body.to_string().len() < 1024, "the error echoes the 4 MiB field: {} bytes", body.to_string().len());

    let (status, body) = localize(&[]);
    assert_eq!(status, 200, "{body}");
    assert_eq!(server.json("/healthz").0, 200);
}

#[test]
fn external_ids_with_path_separators_and_unicode_are_data_not_paths() {
    let (_dir, gallery) = base_gallery_copy();
    let server = Server::start(&gallery, &[], Some(ADMIN_TOKEN));
    // A small 2:1 panorama of noise, so each upload is new and indexes quickly.
    let mut rng = common::Lcg(17);
    let mut upload = |external_id: &str| {
        let pano = image::RgbImage::from_fn(1024, 512, |_, _| {
            image::Rgb([(rng.next_f64() * 255.0) as u8, (rng.next_f64() * 255.0) as u8, 90])
        });
        let jpeg = encode(DynamicImage::ImageRgb8(pano), ImageFormat::Jpeg);
        let (ct, body) =
            multipart(&[("lat", "1"), ("lon", "2"), ("external_id", external_id)], Some((&jpeg, "image/jpeg")));
        let (status, _, reply) =
            server.request("POST", "/v1/admin/panoramas?wait=true", Some(&ct), Some(ADMIN_TOKEN), &body);
        (status, json(&reply))
    };
    let before: Vec<_> = walk(&gallery);
    for external_id in ["../../../../tmp/panoloc-evil", "C:\\Windows\\win.ini", "café/北京/🙂", "a\u{202e}gpj.exe"]
    {
        let (status, job) = upload(external_id);
        assert!(status == 200 || status == 202, "{external_id}: {status} {job}");
        let id = job["panorama_id"].as_i64().unwrap();
        let start = std::time::Instant::now();
        let meta = loop {
            let (status, meta) = server.json(&format!("/v1/panoramas/{id}"));
            if status == 200 {
                break meta;
            }
            assert!(start.elapsed().as_secs() < 180, "panorama {id} not indexed: {status} {meta}");
            std::thread::sleep(std::time::Duration::from_millis(250));
        };
        assert_eq!(meta["external_id"], external_id, "{meta}");
    }
    assert!(!std::path::Path::new("/tmp/panoloc-evil").exists());
    // Every new file is inside the gallery and named by the server, never by a client string.
    for path in walk(&gallery).into_iter().filter(|p| !before.contains(p)) {
        let name = path.to_string_lossy();
        assert!(!name.contains("evil") && !name.contains("win.ini") && !name.contains("café"), "{name}");
    }
}

fn walk(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap().flatten() {
        let path = entry.path();
        if path.is_dir() {
            out.extend(walk(&path));
        } else {
            out.push(path);
        }
    }
    out
}
