//! `panoloc eval --gallery DIR --queries Q.csv`: Recall@N, yaw errors, timings, ANN agreement.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::bail;
use candle_core::Device;
use clap::Args;
use panoloc::encoder::{Encoder, EncoderConfig, preprocess};
use panoloc::eval::{self, DEFAULT_POSITIVE_DIST_M, RECALL_AT};
use panoloc::gallery::{Access, Gallery};
use panoloc::search::{self, SearchParams};
use serde_json::json;

use super::gallery_args::{GalleryDir, SearchArgs, runtime};

#[derive(Args)]
pub struct EvalArgs {
    #[command(flatten)]
    dir: GalleryDir,
    /// A query CSV (`file` plus panorama_id, positives, external_id or lat/lon; optional yaw_deg).
    #[arg(long)]
    queries: PathBuf,
    #[arg(long, default_value_t = DEFAULT_POSITIVE_DIST_M)]
    positive_dist: f64,
    /// `--exact` ranks by brute force only; otherwise both run, to measure ANN against exact.
    #[command(flatten)]
    search: SearchArgs,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    let queries = eval::read_queries(&args.queries)?;
    if queries.is_empty() {
        bail!("{} lists no queries", args.queries.display());
    }
    let gallery = runtime()?.block_on(Gallery::open(&args.dir.gallery, Access::ReadOnly, None))?;
    let snapshot = gallery.snapshot();
    let encoder = Encoder::load(EncoderConfig::from_id(&snapshot.config().encoder)?, &Device::Cpu)?;
    let top = *RECALL_AT.iter().max().expect("non-empty");
    let exact_params = SearchParams { top_n: top, exact: true, ..Default::default() };
    let ann_params = SearchParams { top_n: top, ef: args.search.ef, ann_k: args.search.ann_k, ..Default::default() };
    let (mut hits, mut yaw_errors, mut no_positive) = (Vec::new(), Vec::new(), 0);
    let (mut agree, mut encode_ms, mut ann_ms, mut exact_ms, mut rescore_ms) = (0usize, 0.0, 0.0, 0.0, 0.0);
    for q in &queries {
        let photo = preprocess::open_image(&q.file, preprocess::DEFAULT_MAX_PIXELS)?;
        let start = Instant::now();
        let descriptor = encoder.encode_images(std::slice::from_ref(&photo))?.remove(0);
        encode_ms += start.elapsed().as_secs_f64() * 1e3;
        let start = Instant::now();
        let (exact, _) = search::search(&snapshot, &descriptor, &exact_params)?;
        exact_ms += start.elapsed().as_secs_f64() * 1e3;
        let ranked = if args.search.exact {
            exact.clone()
        } else {
            let (ann, timing) = search::search(&snapshot, &descriptor, &ann_params)?;
            ann_ms += timing.ann;
            rescore_ms += timing.rescore;
            let ids = |h: &[search::Hit]| h.iter().take(10).map(|h| h.panorama.id).collect::<Vec<_>>();
            agree += usize::from(ids(&ann) == ids(&exact));
            ann
        };
        let positives = q.positives(&snapshot, args.positive_dist);
        no_positive += usize::from(positives.is_empty());
        let flags: Vec<bool> = ranked.iter().map(|h| positives.contains(&h.panorama.id)).collect();
        if let (Some(true), Some(truth)) = (flags.first(), q.yaw_deg) {
            // Yaw is only comparable within the query's own panorama.
            let own = ranked[0].panorama.external_id.as_ref().is_some_and(|e| q.external_ids.contains(e))
                || q.panorama_ids.contains(&ranked[0].panorama.id);
            if own {
                yaw_errors.push(eval::yaw_error_deg(ranked[0].yaw_deg, truth));
            }
        }
        hits.push(flags);
    }
    let n = queries.len() as f64;
    let recall = eval::recall_at(&hits, &RECALL_AT);
    let summary = json!({
        "gallery": args.dir.gallery,
        "encoder": snapshot.config().encoder,
        "windows": snapshot.config().windows,
        "panoramas": snapshot.panorama_count(),
        "windows_indexed": snapshot.live_window_count(),
        "queries": queries.len(),
        "queries_without_positives": no_positive,
        "search": if args.search.exact { "exact" } else { "ann" },
        "recall": RECALL_AT.iter().zip(&recall).map(|(k, r)| (format!("r@{k}"), json!(100.0 * r))).collect::<serde_json::Map<_, _>>(),
        "yaw_error_deg": {"median": eval::quantile(&yaw_errors, 0.5), "p90": eval::quantile(&yaw_errors, 0.9), "count": yaw_errors.len()},
        "ms_per_query": {"encode": encode_ms / n, "exact_search": exact_ms / n, "ann": ann_ms / n, "rescore": rescore_ms / n},
        "ann_top10_equals_exact": if args.search.exact { None } else { Some(agree as f64 / n) },
        "ef": args.search.ef,
        "ann_k": args.search.ann_k,
    });
    if args.json {
        println!("{summary}");
        return Ok(());
    }
    println!(
        "{} queries over {} panoramas ({} windows), {} search",
        queries.len(),
        snapshot.panorama_count(),
        snapshot.live_window_count(),
        summary["search"]
    );
    println!("queries without any positive: {no_positive} (counted as misses, the standard protocol)");
    for (k, r) in RECALL_AT.iter().zip(&recall) {
        println!("  R@{k:<2} {:6.2} %", 100.0 * r);
    }
    if let (Some(m), Some(p)) = (eval::quantile(&yaw_errors, 0.5), eval::quantile(&yaw_errors, 0.9)) {
        println!("  |yaw error| of correct top-1 hits: median {m:.1}°, p90 {p:.1}° ({} hits)", yaw_errors.len());
    }
    println!("  per query: encode {:.1} ms, exact search {:.2} ms", encode_ms / n, exact_ms / n);
    if !args.search.exact {
        println!(
            "  ANN search {:.2} ms + re-score {:.2} ms; ANN top-10 = exact top-10 for {:.1} % of queries (ef {}, k {})",
            ann_ms / n,
            rescore_ms / n,
            100.0 * agree as f64 / n,
            args.search.ef,
            args.search.ann_k
        );
    }
    Ok(())
}
