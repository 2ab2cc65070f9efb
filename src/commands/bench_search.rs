//! `panoloc bench search`: query latency (ANN, re-score, exact), bytes per window and build time
//! (catalog transactions and seals, timed apart, as the indexer pays them, without encoding), on
//! a synthetic gallery of clustered unit vectors built through the real gallery code.
//!
//! The vectors come from `eval::synthetic` (one place per 8 panoramas, 16 windows each).

use std::path::PathBuf;
use std::time::Instant;

use clap::Args;
use panoloc::encoder::Descriptor;
use panoloc::eval::synthetic::{self, ClusteredVectors, WINDOWS_PER_PANORAMA};
use panoloc::gallery::{Access, Dtype, Gallery};
use panoloc::search::{self, SearchParams};
use serde_json::json;

use super::gallery_args::runtime;

#[derive(Args)]
pub struct SearchBenchArgs {
    /// Gallery sizes in windows.
    #[arg(long, value_delimiter = ',', default_values_t = [10_000usize, 100_000])]
    windows: Vec<usize>,
    /// Descriptor dimension of the synthetic vectors.
    #[arg(long, default_value_t = 1280)]
    dim: usize,
    /// Queries timed per gallery.
    #[arg(long, default_value_t = 200)]
    queries: usize,
    /// HNSW search breadth.
    #[arg(long, default_value_t = SearchParams::default().ef)]
    ef: usize,
    /// Where to build the galleries (each is removed afterwards); default a temporary directory.
    #[arg(long)]
    dir: Option<PathBuf>,
    /// Store the descriptors as f16 instead of f32.
    #[arg(long)]
    f16: bool,
    /// Seal into segments of this many windows; default one segment per gallery.
    #[arg(long)]
    seal_threshold: Option<usize>,
    /// Panoramas per catalog transaction (`Gallery::add_many`); 1 is one `add` per panorama.
    #[arg(long, default_value_t = synthetic::BATCH)]
    batch: usize,
}

fn rss_bytes() -> u64 {
    std::fs::read_to_string("/proc/self/statm")
        .ok()
        .and_then(|s| s.split_whitespace().nth(1).and_then(|p| p.parse::<u64>().ok()))
        .map_or(0, |pages| pages * 4096)
}

pub fn run(args: SearchBenchArgs) -> anyhow::Result<()> {
    let tmp = tempfile::tempdir()?;
    let root = args.dir.clone().unwrap_or_else(|| tmp.path().to_path_buf());
    println!(
        "# search over synthetic clustered unit vectors, dim {}, {} queries, ef {}",
        args.dim, args.queries, args.ef
    );
    println!(
        "{:>9} {:>9} {:>9} {:>9} {:>9} {:>10} {:>10} {:>9} {:>10} {:>10} {:>10}",
        "windows",
        "build s",
        "add s",
        "seal s",
        "ann ms",
        "rescore ms",
        "exact ms",
        "top10=",
        "disk B/win",
        "ram B/win",
        "inserts/s"
    );
    for &total in &args.windows {
        let dir = root.join(format!("bench-{total}"));
        let _ = std::fs::remove_dir_all(&dir);
        let config = synthetic::gallery_config(args.dim, if args.f16 { Dtype::F16 } else { Dtype::F32 });
        let encoder = config.encoder.clone();
        let panoramas = total.div_ceil(WINDOWS_PER_PANORAMA);
        let mut vectors = ClusteredVectors::new(total as u64, args.dim, panoramas / 8);
        let (build_s, filled) = runtime()?.block_on(async {
            let mut gallery = Gallery::open(&dir, Access::Write, Some(&config)).await?;
            // The fill seals itself, so that seals are timed apart from adds.
            gallery.set_seal_threshold(usize::MAX);
            let start = Instant::now();
            let seal_every = args.seal_threshold.unwrap_or(usize::MAX);
            let filled = synthetic::fill_gallery_timed(
                &gallery,
                &mut vectors,
                panoramas,
                args.queries,
                args.batch,
                Some(seal_every),
            )
            .await?;
            anyhow::Ok((start.elapsed().as_secs_f64(), filled))
        })?;
        let query_rows = filled.queries;
        // Reopen, as a server would, and measure what the loaded gallery costs in RAM.
        let rss_before = rss_bytes();
        let gallery = runtime()?.block_on(Gallery::open(&dir, Access::ReadOnly, None))?;
        let snapshot = gallery.snapshot();
        let stats = runtime()?.block_on(gallery.stats())?;
        let (mut ann_ms, mut rescore_ms, mut exact_ms, mut agree) = (0.0, 0.0, 0.0, 0);
        let params = SearchParams { top_n: 10, ef: args.ef, ..Default::default() };
        for q in &query_rows {
            let d = Descriptor { encoder: encoder.clone(), values: q.clone() };
            let (ann, timing) = search::search(&snapshot, &d, &params)?;
            ann_ms += timing.ann;
            rescore_ms += timing.rescore;
            let start = Instant::now();
            let (exact, _) = search::search(&snapshot, &d, &SearchParams { exact: true, ..params })?;
            exact_ms += start.elapsed().as_secs_f64() * 1e3;
            let ids = |h: &[search::Hit]| h.iter().map(|h| h.panorama.id).collect::<Vec<_>>();
            agree += usize::from(ids(&ann) == ids(&exact));
        }
        let ram = rss_bytes().saturating_sub(rss_before);
        let n = query_rows.len().max(1) as f64;
        let rows = stats.sealed_rows.max(1) as f64;
        println!(
            "{:>9} {:>9.1} {:>9.1} {:>9.1} {:>9.2} {:>10.2} {:>10.2} {:>8.1}% {:>10.0} {:>10.0} {:>10.0}",
            stats.sealed_rows,
            build_s,
            filled.add_s,
            filled.seal_s,
            ann_ms / n,
            rescore_ms / n,
            exact_ms / n,
            100.0 * agree as f64 / n,
            stats.bytes_per_window,
            ram as f64 / rows,
            rows / filled.seal_s
        );
        println!(
            "{}",
            json!({"windows": stats.sealed_rows, "dim": args.dim, "dtype": stats.dtype, "ef": args.ef, "build_s": build_s, "batch": args.batch, "add_s": filled.add_s, "seal_s": filled.seal_s, "segments": stats.segments,
                "ann_ms": ann_ms / n, "rescore_ms": rescore_ms / n, "exact_ms": exact_ms / n,
                "ann_top10_equals_exact": agree as f64 / n, "disk_bytes_per_window": stats.bytes_per_window,
                "ram_bytes_per_window": ram as f64 / rows, "bytes": stats.bytes})
        );
        drop(snapshot);
        drop(gallery);
        let _ = std::fs::remove_dir_all(&dir);
    }
    Ok(())
}
