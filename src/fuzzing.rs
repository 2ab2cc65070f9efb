//! The fuzz targets' entry points, one per reader, each taking the raw input: the stable fuzzer
//! (`crate::fuzz`, run as tests) and cargo-fuzz's targets (`fuzz/`, feature `fuzzing`) both call
//! these, so the two run one code path. Not an API: compiled only for tests and that feature.
//!
//! Each entry point returns the kind of answer it got (the first words of an error, or "ok") and
//! panics where the reader broke a promise (an image past the pixel budget, an upload past the
//! byte limit). State a reader needs (files, a runtime) is made once per thread.

use std::path::PathBuf;

use crate::encoder::preprocess;
use crate::gallery::fuzz_hooks;

/// The readers, by the names that `seeds` and `fuzz/fuzz_targets/` use.
pub const TARGETS: [&str; 4] = ["image_decode", "segment_reader", "graph_reader", "upload_reader"];

/// The decoders' pixel budget: small, so a mutated header that declares a huge image is refused.
pub const MAX_PIXELS: u64 = 1 << 16;
/// The upload reader's byte limit.
pub const MAX_UPLOAD: usize = 1 << 16;
const BOUNDARY: &str = "fuzz-boundary";

/// The valid inputs `target` starts from (a panic for an unknown name).
pub fn seeds(target: &str) -> Vec<Vec<u8>> {
    match target {
        "image_decode" => {
            let image = gradient(48, 24);
            vec![
                encoded(&image, image::ImageFormat::Jpeg),
                encoded(&image, image::ImageFormat::Png),
                encoded(&image, image::ImageFormat::WebP),
                // EXIF orientation 6: rotated 90°.
                crate::photo_exif::jpeg_with_orientation(&encoded(&image, image::ImageFormat::Jpeg), 6).unwrap(),
            ]
        }
        "segment_reader" => {
            let dir = tempfile::tempdir().unwrap();
            fuzz_hooks::segment_seeds(dir.path())
        }
        "graph_reader" => GRAPH.with(|g| g.seeds.clone()),
        "upload_reader" => vec![upload_form()],
        _ => panic!("no fuzz target {target:?}"),
    }
}

/// Decodes an image as a localize photo or a panorama upload is decoded, with the pixel budget.
pub fn image_decode(bytes: &[u8]) -> String {
    let decoded = preprocess::decode_image(bytes, MAX_PIXELS);
    if let Ok(image) = &decoded {
        assert!(u64::from(image.width()) * u64::from(image.height()) <= MAX_PIXELS, "past the pixel budget");
    }
    kind(&decoded)
}

thread_local! {
    static SEGMENT: (tempfile::TempDir, PathBuf) = {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("input.seg");
        (dir, path)
    };
    static GRAPH: GraphState = GraphState::new(true);
    static RAW_GRAPH: GraphState = GraphState::new(false);
    static RUNTIME: tokio::runtime::Runtime =
        tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
}

/// Opens `bytes` as a segment file, as start-up does, and reads every row.
pub fn segment_reader(bytes: &[u8]) -> String {
    SEGMENT.with(|(_, path)| {
        std::fs::write(path, bytes).unwrap();
        kind(&fuzz_hooks::read_segment(path))
    })
}

struct GraphState {
    _dir: tempfile::TempDir,
    seeds: Vec<Vec<u8>>,
    check: fuzz_hooks::GraphCheck,
}

impl GraphState {
    fn new(verified: bool) -> Self {
        let dir = tempfile::tempdir().unwrap();
        let (seeds, check) =
            if verified { fuzz_hooks::graph_seeds(dir.path()) } else { fuzz_hooks::raw_graph_seeds(dir.path()) };
        Self { _dir: dir, seeds, check }
    }
}

/// A segment's graph file read through start-up's checks: the catalog's checksums first, the
/// graph's parser only on a file that matches them.
pub fn graph_reader(bytes: &[u8]) -> String {
    GRAPH.with(|g| kind(&(g.check)(bytes)))
}

/// The graph's parser and a search on the same input, without the checksum in front.
pub fn graph_parser_unverified(bytes: &[u8]) -> String {
    RAW_GRAPH.with(|g| kind(&(g.check)(bytes)))
}

/// `bytes` as the body of a multipart panorama upload, through the upload reader with its limit.
pub fn upload_reader(bytes: &[u8]) -> String {
    let request = axum::http::Request::builder()
        .method("POST")
        .uri("/v1/admin/panoramas")
        .header("content-type", format!("multipart/form-data; boundary={BOUNDARY}"))
        .body(axum::body::Body::from(bytes.to_vec()))
        .unwrap();
    let read = RUNTIME
        .with(|runtime| runtime.block_on(crate::api::upload::read_upload(request, MAX_UPLOAD, Default::default())));
    match read {
        Ok(upload) => {
            assert!(upload.bytes.len() <= MAX_UPLOAD, "past the byte limit");
            "ok".into()
        }
        Err(err) => format!("{} {}", err.status, err.code),
    }
}

/// The first words of an error, as the kind of answer.
pub fn kind<T>(result: &anyhow::Result<T>) -> String {
    match result {
        Ok(_) => "ok".into(),
        Err(err) => {
            let text = err.to_string();
            // Numbers would make every answer distinct.
            text.split_whitespace()
                .filter(|w| !w.chars().any(|c| c.is_ascii_digit()))
                .take(6)
                .collect::<Vec<_>>()
                .join(" ")
        }
    }
}

fn encoded(image: &image::RgbImage, format: image::ImageFormat) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    image.write_to(&mut out, format).unwrap();
    out.into_inner()
}

fn gradient(width: u32, height: u32) -> image::RgbImage {
    image::RgbImage::from_fn(width, height, |x, y| image::Rgb([(x * 7) as u8, (y * 11) as u8, ((x + y) * 3) as u8]))
}

/// A panorama upload: three fields and a small JPEG.
fn upload_form() -> Vec<u8> {
    let image = encoded(&gradient(16, 8), image::ImageFormat::Jpeg);
    let mut form = Vec::new();
    for (name, value) in [("lat", "48.1"), ("lon", "2.3"), ("external_id", "a/b")] {
        form.extend_from_slice(
            format!("--{BOUNDARY}\r\ncontent-disposition: form-data; name=\"{name}\"\r\n\r\n{value}\r\n").as_bytes(),
        );
    }
    form.extend_from_slice(
        format!(
            "--{BOUNDARY}\r\ncontent-disposition: form-data; name=\"image\"; filename=\"p.jpg\"\r\ncontent-type: \
             image/jpeg\r\n\r\n"
        )
        .as_bytes(),
    );
    form.extend_from_slice(&image);
    form.extend_from_slice(format!("\r\n--{BOUNDARY}--\r\n").as_bytes());
    form
}
