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

mod targets {
    use super::*;
    use crate::fuzzing;

    /// Runs `fuzzing`'s entry point for `target` from its seeds.
    fn fuzz(target: &'static str, check: fn(&[u8]) -> String) {
        run(target, fuzzing::seeds(target), check);
    }

    #[test]
    fn fuzz_image_decoding_with_limits() {
        fuzz("image_decode", fuzzing::image_decode);
    }

    #[test]
    fn fuzz_segment_reader() {
        fuzz("segment_reader", fuzzing::segment_reader);
    }

    #[test]
    fn fuzz_graph_reader_at_start_up() {
        fuzz("graph_reader", fuzzing::graph_reader);
    }

    /// The flat graph's parser and search on damaged files, without the checksum in front: unlike
    /// hnsw_rs's loader (which aborted the process, see docs/RELIABILITY.md) it must refuse them.
    #[test]
    fn fuzz_the_graph_parser_unverified() {
        run("graph_parser", fuzzing::seeds("graph_reader"), fuzzing::graph_parser_unverified);
    }

    #[test]
    fn fuzz_the_upload_reader() {
        fuzz("upload_reader", fuzzing::upload_reader);
    }

    /// The graph seeds are the same bytes in every process, so a corpus written by one run (for
    /// cargo-fuzz) still matches the checksums another run's reader holds.
    #[test]
    fn graph_seeds_are_reproducible() {
        let dir = tempfile::tempdir().unwrap();
        let (again, check) = crate::gallery::fuzz_hooks::graph_seeds(dir.path());
        assert_eq!(again, fuzzing::seeds("graph_reader"));
        assert_eq!(check(&again[0]).unwrap(), 24, "the seed is a valid graph");
    }

    /// Writes every target's seeds to `$PANOLOC_FUZZ_CORPUS/<target>/` (cargo-fuzz's corpus;
    /// `scripts/cargo_fuzz.sh` runs it), so both fuzzers start from the same inputs.
    #[test]
    #[ignore]
    fn write_seed_corpus() {
        let root = PathBuf::from(std::env::var("PANOLOC_FUZZ_CORPUS").expect("PANOLOC_FUZZ_CORPUS"));
        for target in fuzzing::TARGETS {
            let dir = root.join(target);
            std::fs::create_dir_all(&dir).unwrap();
            for (i, seed) in fuzzing::seeds(target).iter().enumerate() {
                std::fs::write(dir.join(format!("seed-{i}")), seed).unwrap();
            }
        }
    }
}
