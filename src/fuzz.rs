//! A small seeded mutation fuzzer on stable Rust, run as ordinary tests: each target starts from
//! valid inputs, applies a few random mutations (bit flips, interesting integers, cut, copied or
//! repeated ranges) and runs the reader on them. A panic or an input slower than [`SLOW`] is a
//! finding: the input is written to `target/fuzz-findings/` and the test fails. Inputs that give a
//! new kind of answer (a new error message) join the corpus, a cheap stand-in for coverage.
//!
//! A test run makes `PANOLOC_FUZZ_ITERS` attempts per target (default 300); `scripts/fuzz.sh`
//! runs each for `PANOLOC_FUZZ_SECONDS` instead. `PANOLOC_FUZZ_SEED` replays a run.

use std::collections::BTreeMap;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use crate::rng::Rng;

/// An input that takes longer than this is a finding (a decoder stuck on a bomb).
const SLOW: Duration = Duration::from_secs(2);

/// What one run of a target did.
#[derive(Debug)]
pub struct Summary {
    pub target: &'static str,
    pub iterations: u64,
    pub seconds: f64,
    /// Distinct answers (the first words of each error, or "ok") and how often.
    pub outcomes: BTreeMap<String, u64>,
    pub corpus: usize,
}

fn env_u64(name: &str) -> Option<u64> {
    std::env::var(name).ok().and_then(|v| v.parse().ok())
}

/// Runs `check` on mutations of `seeds`; `check` returns the kind of answer it got.
pub fn run(target: &'static str, seeds: Vec<Vec<u8>>, mut check: impl FnMut(&[u8]) -> String) -> Summary {
    let seconds = std::env::var("PANOLOC_FUZZ_SECONDS").ok().and_then(|v| v.parse::<f64>().ok());
    let iterations = env_u64("PANOLOC_FUZZ_ITERS").unwrap_or(300);
    let seed = env_u64("PANOLOC_FUZZ_SEED").unwrap_or(0x5eed_f022);
    let mut rng = Rng::new(seed ^ target.bytes().fold(0u64, |h, b| h.wrapping_mul(31).wrapping_add(u64::from(b))));
    let mut corpus = seeds;
    let mut outcomes: BTreeMap<String, u64> = BTreeMap::new();
    let start = Instant::now();
    let mut done = 0u64;
    loop {
        match seconds {
            Some(s) if start.elapsed().as_secs_f64() >= s => break,
            None if done >= iterations => break,
            _ => {}
        }
        let input = mutate(&mut rng, &corpus);
        let began = Instant::now();
        let outcome = catch_unwind(AssertUnwindSafe(|| check(&input)));
        let took = began.elapsed();
        done += 1;
        match outcome {
            Ok(kind) if took <= SLOW => {
                let kind: String = kind.split_whitespace().take(6).collect::<Vec<_>>().join(" ");
                let count = outcomes.entry(kind).or_insert(0);
                if *count == 0 && corpus.len() < 256 {
                    corpus.push(input);
                }
                *count += 1;
            }
            Ok(_) => finding(target, seed, done, &input, &format!("took {took:?}")),
            Err(panic) => {
                let message = panic
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_default();
                finding(target, seed, done, &input, &format!("panicked: {message}"))
            }
        }
    }
    let summary =
        Summary { target, iterations: done, seconds: start.elapsed().as_secs_f64(), outcomes, corpus: corpus.len() };
    eprintln!(
        "fuzz {}: {} inputs in {:.1} s, {} kinds of answer, corpus {}, no finding (seed {seed:#x})",
        summary.target,
        summary.iterations,
        summary.seconds,
        summary.outcomes.len(),
        summary.corpus
    );
    summary
}

fn finding(target: &str, seed: u64, iteration: u64, input: &[u8], what: &str) -> ! {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("target/fuzz-findings");
    let _ = std::fs::create_dir_all(&dir);
    let path = dir.join(format!("{target}-{seed:x}-{iteration}.bin"));
    let _ = std::fs::write(&path, input);
    panic!("fuzz {target}: input {iteration} (seed {seed:#x}) {what}; saved as {}", path.display());
}

/// One to four mutations of a corpus entry.
fn mutate(rng: &mut Rng, corpus: &[Vec<u8>]) -> Vec<u8> {
    let mut data = corpus[rng.below(corpus.len())].clone();
    for _ in 0..1 + rng.below(4) {
        if data.is_empty() {
            data.push(rng.next_u64() as u8);
            continue;
        }
        let at = rng.below(data.len());
        match rng.below(8) {
            0 => data[at] ^= 1 << rng.below(8),
            1 => data[at] = [0, 0xff, 0x7f, 0x80, 1][rng.below(5)],
            2 => {
                let value: u32 = [0, 1, 0xff, 0xffff, 0x7fff_ffff, u32::MAX, 1 << 16, 1 << 24][rng.below(8)];
                let bytes = value.to_le_bytes();
                let n = bytes.len().min(data.len() - at);
                data[at..at + n].copy_from_slice(&bytes[..n]);
            }
            3 => data.truncate(at),
            4 => {
                let end = (at + 1 + rng.below(64)).min(data.len());
                data.drain(at..end);
            }
            5 => {
                let end = (at + 1 + rng.below(256)).min(data.len());
                let chunk = data[at..end].to_vec();
                let to = rng.below(data.len());
                data.splice(to..to, chunk);
            }
            6 => {
                let other = &corpus[rng.below(corpus.len())];
                if !other.is_empty() {
                    let from = rng.below(other.len());
                    let end = (from + 1 + rng.below(128)).min(other.len());
                    let to = rng.below(data.len());
                    let n = (end - from).min(data.len() - to);
                    data[to..to + n].copy_from_slice(&other[from..from + n]);
                }
            }
            _ => {
                let u64_at = at.min(data.len().saturating_sub(8));
                let value: u64 = [0, u64::MAX, 1 << 40, 1 << 62][rng.below(4)];
                let bytes = value.to_le_bytes();
                let n = 8.min(data.len() - u64_at);
                data[u64_at..u64_at + n].copy_from_slice(&bytes[..n]);
            }
        }
    }
    data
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

mod targets {
    use super::*;
    use crate::encoder::preprocess;

    fn encoded(image: &image::RgbImage, format: image::ImageFormat) -> Vec<u8> {
        let mut out = std::io::Cursor::new(Vec::new());
        image.write_to(&mut out, format).unwrap();
        out.into_inner()
    }

    fn gradient(width: u32, height: u32) -> image::RgbImage {
        image::RgbImage::from_fn(width, height, |x, y| image::Rgb([(x * 7) as u8, (y * 11) as u8, ((x + y) * 3) as u8]))
    }

    /// A JPEG with an EXIF APP1 segment that declares an orientation (6: rotated 90°).
    fn jpeg_with_exif(image: &image::RgbImage) -> Vec<u8> {
        let jpeg = encoded(image, image::ImageFormat::Jpeg);
        let mut tiff = b"II*\0\x08\0\0\0".to_vec();
        tiff.extend_from_slice(&1u16.to_le_bytes());
        tiff.extend_from_slice(&0x0112u16.to_le_bytes());
        tiff.extend_from_slice(&3u16.to_le_bytes());
        tiff.extend_from_slice(&1u32.to_le_bytes());
        tiff.extend_from_slice(&6u32.to_le_bytes());
        tiff.extend_from_slice(&0u32.to_le_bytes());
        let mut app1 = b"Exif\0\0".to_vec();
        app1.extend_from_slice(&tiff);
        let mut out = jpeg[..2].to_vec();
        out.extend_from_slice(&[0xFF, 0xE1]);
        out.extend_from_slice(&((app1.len() + 2) as u16).to_be_bytes());
        out.extend_from_slice(&app1);
        out.extend_from_slice(&jpeg[2..]);
        out
    }

    #[test]
    fn fuzz_image_decoding_with_limits() {
        let image = gradient(48, 24);
        let seeds = vec![
            encoded(&image, image::ImageFormat::Jpeg),
            encoded(&image, image::ImageFormat::Png),
            encoded(&image, image::ImageFormat::WebP),
            jpeg_with_exif(&image),
        ];
        // A small budget, so a mutated header that declares a huge image is refused, not decoded.
        run("image_decode", seeds, |bytes| {
            let decoded = preprocess::decode_image(bytes, 1 << 16);
            if let Ok(image) = &decoded {
                assert!(u64::from(image.width()) * u64::from(image.height()) <= 1 << 16, "past the pixel budget");
            }
            kind(&decoded)
        });
    }

    #[test]
    fn fuzz_segment_reader() {
        let dir = tempfile::tempdir().unwrap();
        let seeds = crate::gallery::fuzz_hooks::segment_seeds(dir.path());
        let path = dir.path().join("input.seg");
        run("segment_reader", seeds, |bytes| {
            std::fs::write(&path, bytes).unwrap();
            kind(&crate::gallery::fuzz_hooks::read_segment(&path))
        });
    }

    #[test]
    fn fuzz_graph_reader_at_start_up() {
        let dir = tempfile::tempdir().unwrap();
        let (seeds, checked) = crate::gallery::fuzz_hooks::graph_seeds(dir.path());
        run("graph_reader", seeds, |bytes| kind(&checked(bytes)));
    }

    /// hnsw_rs's own loader on damaged dumps, without panoloc's checksum in front. Not a test:
    /// it is expected to die (see docs/RELIABILITY.md), which is why start-up never calls it on
    /// an unverified dump. `scripts/fuzz.sh` runs it in a child process and records how it ends.
    #[test]
    #[ignore]
    fn fuzz_hnsw_rs_loader_unverified() {
        let dir = tempfile::tempdir().unwrap();
        let (seeds, load) = crate::gallery::fuzz_hooks::raw_graph_seeds(dir.path());
        run("hnsw_rs_loader", seeds, |bytes| kind(&load(bytes)));
    }

    #[test]
    fn fuzz_the_upload_reader() {
        let image = encoded(&gradient(16, 8), image::ImageFormat::Jpeg);
        let boundary = "fuzz-boundary";
        let mut form = Vec::new();
        for (name, value) in [("lat", "48.1"), ("lon", "2.3"), ("external_id", "a/b")] {
            form.extend_from_slice(
                format!("--{boundary}\r\ncontent-disposition: form-data; name=\"{name}\"\r\n\r\n{value}\r\n")
                    .as_bytes(),
            );
        }
        form.extend_from_slice(
            format!(
                "--{boundary}\r\ncontent-disposition: form-data; name=\"image\"; filename=\"p.jpg\"\r\ncontent-type: \
                 image/jpeg\r\n\r\n"
            )
            .as_bytes(),
        );
        form.extend_from_slice(&image);
        form.extend_from_slice(format!("\r\n--{boundary}--\r\n").as_bytes());
        let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
        run("upload_reader", vec![form], |bytes| {
            let request = axum::http::Request::builder()
                .method("POST")
                .uri("/v1/admin/panoramas")
                .header("content-type", format!("multipart/form-data; boundary={boundary}"))
                .body(axum::body::Body::from(bytes.to_vec()))
                .unwrap();
            let read = runtime.block_on(crate::api::upload::read_upload(request, 1 << 16, Default::default()));
            match read {
                Ok(upload) => {
                    assert!(upload.bytes.len() <= 1 << 16, "past the byte limit");
                    "ok".into()
                }
                Err(err) => format!("{} {}", err.status, err.code),
            }
        });
    }
}
