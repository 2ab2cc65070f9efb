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
use panoloc::gallery::{Access, DEFAULT_EF_CONSTRUCTION, Dtype, Gallery, GraphCodes, MergePolicy};
use panoloc::search::{self, SearchParams};
use serde_json::json;

use super::gallery_args::runtime;

#[derive(Args)]
pub struct SearchBenchArgs {
    /// Gallery sizes in windows, e.g. `100000,1000000`.
    #[arg(long, value_delimiter = ',', default_values_t = [10_000usize, 100_000])]
    windows: Vec<usize>,
    /// Descriptor dimension of the synthetic vectors: 512 is the default encoder's whitened
    /// `+pca512` descriptor, 12288 its raw VLAD.
    #[arg(long, default_value_t = 512)]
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
    /// Merge the seals as a server would, with this merge factor (`gallery::MergePolicy`), and
    /// count the merges in the build time; default no merges.
    #[arg(long)]
    merge_factor: Option<usize>,
    /// Panoramas per catalog transaction (`Gallery::add_many`); 1 is one `add` per panorama.
    #[arg(long, default_value_t = synthetic::BATCH)]
    batch: usize,
    /// What the graphs walk on: `int8` codes in the graph file, or the segment's own `rows`
    /// (no copy; with `--f16`, the smallest gallery).
    #[arg(long, default_value = "int8", value_parser = ["int8", "rows"])]
    graph_codes: String,
    /// Candidates kept per insertion while building each graph (`AnnParams::ef_construction`).
    #[arg(long, default_value_t = DEFAULT_EF_CONSTRUCTION)]
    ef_construction: usize,
    /// Also print, as the last line per gallery size, one JSON object with the figures.
    #[arg(long)]
    json: bool,
}

/// This process's resident set in bytes, from /proc (Linux); 0 where it cannot be read.
pub(super) fn rss_bytes() -> u64 {
    std::fs::read_to_string("/proc/self/statm")
        .ok()
        .and_then(|s| s.split_whitespace().nth(1).and_then(|p| p.parse::<u64>().ok()))
        .map_or(0, |pages| pages * 4096)
}

/// The `q`-quantile (0..=1) of `values` by the nearest-rank method; 0 when empty.
fn quantile(values: &[f64], q: f64) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    let rank = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    sorted[rank - 1]
}

/// Per-query times in milliseconds of one way of searching.
#[derive(Default)]
struct Latencies(Vec<f64>);

impl Latencies {
    fn p50(&self) -> f64 {
        quantile(&self.0, 0.5)
    }
    fn p99(&self) -> f64 {
        quantile(&self.0, 0.99)
    }
    fn mean(&self) -> f64 {
        self.0.iter().sum::<f64>() / self.0.len().max(1) as f64
    }
}

pub fn run(args: SearchBenchArgs) -> anyhow::Result<()> {
    let tmp = tempfile::tempdir()?;
    let root = args.dir.clone().unwrap_or_else(|| tmp.path().to_path_buf());
    println!(
        "# search over synthetic clustered unit vectors, dim {}, {} queries, ef {}, {} threads",
        args.dim,
        args.queries,
        args.ef,
        rayon::current_num_threads()
    );
    println!(
        "{:>9} {:>4} {:>8} {:>8} {:>8} {:>8} {:>8} {:>9} {:>9} {:>8} {:>8} {:>7} {:>9} {:>9} {:>8}",
        "windows",
        "segs",
        "build s",
        "win/s",
        "seal s",
        "reopen s",
        "ann p50",
        "+resc p50",
        "+resc p99",
        "exact50",
        "exact99",
        "top10=",
        "disk B/w",
        "ram B/w",
        "ins/s"
    );
    for &total in &args.windows {
        let dir = root.join(format!("bench-{total}"));
        let _ = std::fs::remove_dir_all(&dir);
        let config = synthetic::gallery_config(args.dim, if args.f16 { Dtype::F16 } else { Dtype::F32 });
        let encoder = config.encoder.clone();
        let panoramas = total.div_ceil(WINDOWS_PER_PANORAMA);
        let mut vectors = ClusteredVectors::new(total as u64, args.dim, panoramas / 8);
        let (build_s, filled, merges, merge_s) = runtime()?.block_on(async {
            let mut gallery = Gallery::open(&dir, Access::Write, Some(&config)).await?;
            // The fill seals itself, so that seals are timed apart from adds.
            gallery.set_seal_threshold(usize::MAX);
            gallery.set_graph_codes(if args.graph_codes == "rows" { GraphCodes::Rows } else { GraphCodes::Int8 });
            gallery.set_ef_construction(args.ef_construction);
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
            // The merges the policy would have run between those seals: the same rewrites, timed apart.
            let merge_start = Instant::now();
            let merges = match args.merge_factor {
                Some(merge_factor) => {
                    gallery.set_merge_policy(MergePolicy { merge_factor, ..Default::default() });
                    gallery.set_seal_threshold(seal_every);
                    gallery.merge_until_settled().await?
                }
                None => 0,
            };
            let merge_s = merge_start.elapsed().as_secs_f64();
            let build_s = start.elapsed().as_secs_f64();
            // A clean close checkpoints the catalog's WAL, so the reopen below reads one file.
            gallery.close().await;
            anyhow::Ok((build_s, filled, merges, merge_s))
        })?;
        drop(vectors);
        if args.merge_factor.is_some() {
            eprintln!("{merges} merges in {merge_s:.1} s (in the build time)");
        }
        let query_rows = filled.queries;
        // Reopen, as a server would, and measure what the loaded gallery costs in RAM.
        let rss_before = rss_bytes();
        let start = Instant::now();
        let gallery = runtime()?.block_on(Gallery::open(&dir, Access::ReadOnly, None))?;
        let reopen_s = start.elapsed().as_secs_f64();
        let snapshot = gallery.snapshot();
        let stats = runtime()?.block_on(gallery.stats())?;
        let (mut ann, mut ann_rescore, mut exact, mut agree) =
            (Latencies::default(), Latencies::default(), Latencies::default(), 0);
        let params = SearchParams { top_n: 10, ef: args.ef, ..Default::default() };
        for q in &query_rows {
            let d = Descriptor { encoder: encoder.clone(), values: q.clone() };
            let start = Instant::now();
            let (ann_hits, timing) = search::search(&snapshot, &d, &params)?;
            ann_rescore.0.push(start.elapsed().as_secs_f64() * 1e3);
            ann.0.push(timing.ann);
            let start = Instant::now();
            let (exact_hits, _) = search::search(&snapshot, &d, &SearchParams { exact: true, ..params })?;
            exact.0.push(start.elapsed().as_secs_f64() * 1e3);
            let ids = |h: &[search::Hit]| h.iter().map(|h| h.panorama.id).collect::<Vec<_>>();
            agree += usize::from(ids(&ann_hits) == ids(&exact_hits));
        }
        let ram = rss_bytes().saturating_sub(rss_before);
        let n = query_rows.len().max(1) as f64;
        let rows = stats.sealed_rows.max(1) as f64;
        // Everything the gallery needs on disk but the (synthetic, 8-byte) images.
        let disk = stats.bytes.catalog + stats.bytes.segments + stats.bytes.ann;
        let disk_per_window = disk as f64 / rows;
        println!(
            "{:>9} {:>4} {:>8.1} {:>8.0} {:>8.1} {:>8.2} {:>8.2} {:>9.2} {:>9.2} {:>8.2} {:>8.2} {:>6.1}% {:>9.0} {:>9.0} {:>8.0}",
            stats.sealed_rows,
            stats.segments,
            build_s,
            rows / build_s,
            filled.seal_s,
            reopen_s,
            ann.p50(),
            ann_rescore.p50(),
            ann_rescore.p99(),
            exact.p50(),
            exact.p99(),
            100.0 * agree as f64 / n,
            disk_per_window,
            ram as f64 / rows,
            rows / filled.seal_s
        );
        if args.json {
            println!(
                "{}",
                json!({
                    "windows": stats.sealed_rows, "dim": args.dim,
                    "ann_rescore_ms_p50": ann_rescore.p50(), "ann_rescore_ms_p99": ann_rescore.p99(),
                    "exact_ms_p50": exact.p50(), "top10_equals_exact": agree as f64 / n,
                    "disk_bytes_per_window": disk_per_window, "build_windows_per_s": rows / build_s,
                    "reopen_s": reopen_s,
                    "dtype": stats.dtype, "graph": args.graph_codes, "ef": args.ef, "ef_construction": args.ef_construction, "segments": stats.segments, "queries": query_rows.len(),
                    "ann_ms_p50": ann.p50(), "ann_ms_mean": ann.mean(), "ann_rescore_ms_mean": ann_rescore.mean(),
                    "exact_ms_p99": exact.p99(), "exact_ms_mean": exact.mean(),
                    "build_s": build_s, "add_s": filled.add_s, "seal_s": filled.seal_s,
                    "seal_windows_per_s": rows / filled.seal_s, "batch": args.batch,
                    "merges": merges, "merge_s": merge_s,
                    "ram_bytes_per_window": ram as f64 / rows, "bytes": stats.bytes,
                })
            );
        }
        drop(snapshot);
        drop(gallery);
        let _ = std::fs::remove_dir_all(&dir);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::quantile;

    #[test]
    fn quantiles_are_nearest_rank() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(quantile(&v, 0.5), 50.0);
        assert_eq!(quantile(&v, 0.99), 99.0);
        assert_eq!(quantile(&[3.0, 1.0, 2.0], 0.5), 2.0);
        assert_eq!(quantile(&[], 0.5), 0.0);
    }
}
