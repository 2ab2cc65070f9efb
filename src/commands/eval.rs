//! `panoloc eval --gallery DIR --queries Q` (or `--database-url postgres://...`): Recall@N, yaw
//! errors, timings, ANN agreement, and optionally every query's answers (`--predictions`) and an
//! HTML report (`--report`, from a directory's stored images).

use std::path::PathBuf;

use anyhow::bail;
use candle_core::Device;
use clap::Args;
use panoloc::encoder::{Encoder, EncoderConfig};
use panoloc::eval::report::{self, ReportOptions};
use panoloc::eval::{self, DEFAULT_POSITIVE_DIST_M, EvalOptions, QueryTruth, RECALL_AT, predictions};
use panoloc::gallery::{Access, Gallery, PanoramaRecord, Store, StoreView};
use panoloc::geo::UtmZone;
use panoloc::pgstore::{PgOptions, PgStore};
use panoloc::rerank::Reranker;
use panoloc::weights;
use serde_json::json;

use super::embed::HeadArg;
use super::gallery_args::{SearchArgs, StoreArgs, postgres_runtime, runtime};

#[derive(Args)]
pub struct EvalArgs {
    #[command(flatten)]
    store: StoreArgs,
    /// A query CSV (`file` plus panorama_id, positives, external_id or lat/lon; optional yaw_deg,
    /// exclude, protocol), or a Pitts250k-P2E split folder (`queries_split/@utm_e@utm_n@...@.jpg`).
    #[arg(long)]
    queries: PathBuf,
    /// UTM zone of Pitts250k-style query names that do not carry one, e.g. 17T.
    #[arg(long)]
    utm_zone: Option<String>,
    /// A panorama within this distance (metres) of a query's position is a positive.
    #[arg(long, default_value_t = DEFAULT_POSITIVE_DIST_M)]
    positive_dist: f64,
    /// `--exact` ranks by brute force only; otherwise both run, to measure ANN against exact.
    #[command(flatten)]
    search: SearchArgs,
    /// ANN only, without the brute-force search that measures it (a full scan of every window per
    /// query: the slow part of an eval over Postgres).
    #[arg(long, conflicts_with = "exact")]
    ann_only: bool,
    #[command(flatten)]
    head: HeadArg,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
    /// Write every query's top 20 to FILE (.csv: a row per answer; .jsonl: an object per query).
    #[arg(long)]
    predictions: Option<PathBuf>,
    /// Answers kept per query (at least 20, what Recall@20 needs). A replay that fuses two
    /// galleries' scores wants every panorama's: `--exact --predictions-top 100000`.
    #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u64).range(20..))]
    predictions_top: u64,
    /// Write a self-contained HTML report (sample matches, recall curve, yaw histogram).
    #[arg(long)]
    report: Option<PathBuf>,
    /// Queries shown in the report.
    #[arg(long, default_value_t = 24)]
    report_sample: usize,
}

pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    let zone = args.utm_zone.as_deref().map(UtmZone::parse).transpose()?;
    let queries = eval::load_queries(&args.queries, zone)?;
    if queries.is_empty() {
        bail!("{} lists no queries", args.queries.display());
    }
    if let Some(url) = &args.store.database_url {
        if args.report.is_some() {
            bail!("--report shows the stored images of a gallery directory; a Postgres gallery has none on disk");
        }
        // The searches wait on this runtime's workers from this thread (see `panoloc::pgstore::PgView`).
        let rt = postgres_runtime()?;
        let store = rt.block_on(PgStore::open(url, None, &PgOptions::default()))?;
        let snapshot = store.snapshot();
        let reranker = args.search.reranker(&*snapshot)?;
        return evaluate(&args, &queries, &*snapshot, reranker.as_ref(), None);
    }
    let gallery = runtime()?.block_on(Gallery::open(&args.store.dir.gallery, Access::ReadOnly, None))?;
    let reranker = args.search.reranker(&*gallery.snapshot())?;
    let image_path = |p: &PanoramaRecord| gallery.image_path(p);
    evaluate(&args, &queries, &*Store::snapshot(&gallery), reranker.as_ref(), Some(&image_path))
}

/// Evaluates `queries` against one view of the gallery and prints the summary; `image_path` finds
/// a panorama's stored image for `--report`.
fn evaluate(
    args: &EvalArgs,
    queries: &[QueryTruth],
    snapshot: &dyn StoreView,
    reranker: Option<&Reranker>,
    image_path: Option<&dyn Fn(&PanoramaRecord) -> PathBuf>,
) -> anyhow::Result<()> {
    args.head.check_gallery(&snapshot.config().encoder)?;
    let config = EncoderConfig::from_id(&snapshot.config().encoder)?;
    let encoder = Encoder::load(config, weights::var_builder(config.model, &Device::Cpu)?)?;
    let top_n = (*RECALL_AT.iter().max().expect("non-empty")).max(args.predictions_top as usize);
    let options = EvalOptions {
        positive_dist_m: args.positive_dist,
        search: args.search.params(top_n),
        ann_only: args.ann_only,
        progress: true,
    };
    let outcomes = eval::evaluate(snapshot, &encoder, queries, &options, reranker)?;
    let s = eval::summarize(&outcomes);
    if let Some(path) = &args.predictions {
        predictions::write_predictions(path, &outcomes)?;
    }
    let percent = |r: &[f64]| {
        RECALL_AT.iter().zip(r).map(|(k, r)| (format!("r@{k}"), json!(100.0 * r))).collect::<serde_json::Map<_, _>>()
    };
    let search = if args.search.exact { "exact" } else { "ann" };
    if let (Some(path), Some(image_path)) = (&args.report, image_path) {
        let context = vec![
            ("gallery".to_owned(), args.store.describe()),
            ("encoder".to_owned(), snapshot.config().encoder.to_string()),
            ("windows".to_owned(), serde_json::to_string(&snapshot.config().windows)?),
            ("panoramas".to_owned(), snapshot.panorama_count().to_string()),
            ("queries file".to_owned(), args.queries.display().to_string()),
            ("positive distance".to_owned(), format!("{} m", args.positive_dist)),
            ("search".to_owned(), search.to_owned()),
        ];
        report::write_report(
            path,
            &outcomes,
            &s,
            snapshot,
            image_path,
            &ReportOptions { sample: args.report_sample, context },
        )?;
    }
    // One name when the queries agree (a `make-queries` set), null when the file does not say.
    let protocol = (!s.protocols.is_empty()).then(|| s.protocols.join("+"));
    let summary = json!({
        "gallery": args.store.describe(),
        "protocol": protocol,
        "encoder": snapshot.config().encoder,
        "windows": snapshot.config().windows,
        "panoramas": snapshot.panorama_count(),
        "windows_indexed": snapshot.live_window_count(),
        "queries": s.queries,
        "queries_without_positives": s.queries_without_positives,
        "queries_with_exclusions": s.queries_with_exclusions,
        "unreadable_queries": outcomes
            .iter()
            .filter_map(|o| o.unreadable.as_ref().map(|why| json!({"file": o.file, "error": why})))
            .collect::<Vec<_>>(),
        "positive_dist_m": args.positive_dist,
        "search": search,
        "recall": percent(&s.recall),
        "queries_naming_a_panorama": s.queries_naming_a_panorama,
        "own_panorama_recall": s.own_panorama_recall.as_deref().map(percent),
        "yaw_error_deg": {
            "median": eval::quantile(&s.yaw_errors_deg, 0.5),
            "p90": eval::quantile(&s.yaw_errors_deg, 0.9),
            "count": s.yaw_errors_deg.len(),
        },
        "ms_per_query": {
            "encode": s.mean_ms.encode,
            "exact_search": s.mean_ms.exact_search,
            "ann": s.mean_ms.ann,
            "rescore": s.mean_ms.rescore,
            "rerank": s.mean_ms.rerank,
        },
        "rerank": reranker.map(|r| json!({"k": r.params.k, "weight": r.params.weight})),
        "ann_top10_equals_exact": s.ann_top10_equals_exact,
        "ef": args.search.ef,
        "ann_k": args.search.ann_k,
    });
    if args.json {
        println!("{summary}");
        return Ok(());
    }
    println!(
        "{} queries over {} panoramas ({} windows), {search} search",
        s.queries,
        snapshot.panorama_count(),
        snapshot.live_window_count(),
    );
    if let Some(p) = &protocol {
        println!("protocol: {p}");
    }
    if s.queries_with_exclusions > 0 {
        println!(
            "queries excluding panoramas from their ranking (e.g. their source, for `neighbour`): {}",
            s.queries_with_exclusions
        );
    }
    if s.unreadable_queries > 0 {
        println!("queries whose photo could not be read (counted as misses): {}", s.unreadable_queries);
        for o in outcomes.iter().filter(|o| o.unreadable.is_some()) {
            println!("  {}: {}", o.file.display(), o.unreadable.as_deref().unwrap_or_default());
        }
    }
    println!(
        "queries without any positive: {} (they stay in the denominator and count as misses, the standard protocol)",
        s.queries_without_positives
    );
    println!("place-level recall (own panorama, or any within {} m):", args.positive_dist);
    for (k, r) in RECALL_AT.iter().zip(&s.recall) {
        println!("  R@{k:<2} {:6.2} %", 100.0 * r);
    }
    if let Some(own) = &s.own_panorama_recall {
        println!(
            "panorama-level recall (the query's own panorama only, over the {} queries that name one):",
            s.queries_naming_a_panorama
        );
        for (k, r) in RECALL_AT.iter().zip(own) {
            println!("  R@{k:<2} {:6.2} %", 100.0 * r);
        }
    }
    let e = &s.yaw_errors_deg;
    if let (Some(m), Some(p)) = (eval::quantile(e, 0.5), eval::quantile(e, 0.9)) {
        println!("|yaw error| of correct top-1 hits: median {m:.1}°, p90 {p:.1}° ({} hits)", e.len());
    }
    println!("per query: encode {:.1} ms, exact search {:.2} ms", s.mean_ms.encode, s.mean_ms.exact_search);
    if let Some(agree) = s.ann_top10_equals_exact {
        println!(
            "ANN search {:.2} ms + re-score {:.2} ms; ANN top-10 = exact top-10 for {:.1} % of queries (ef {}, k {})",
            s.mean_ms.ann,
            s.mean_ms.rescore,
            100.0 * agree,
            args.search.ef,
            args.search.ann_k
        );
    }
    if let Some(path) = &args.predictions {
        println!("predictions: {}", path.display());
    }
    if let Some(path) = &args.report {
        println!("report: {}", path.display());
    }
    Ok(())
}
