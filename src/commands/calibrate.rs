//! `panoloc calibrate --gallery DIR --queries Q.csv`: fits the confidence model on held-out
//! queries (see `search::confidence`), reports its reliability, and with `--write` stores it in
//! the gallery. `--check` only measures the gallery's current calibration on the queries.

use std::path::PathBuf;

use anyhow::bail;
use candle_core::Device;
use clap::Args;
use panoloc::encoder::{Encoder, EncoderConfig, preprocess};
use panoloc::eval::{self, DEFAULT_POSITIVE_DIST_M};
use panoloc::gallery::{Access, Gallery};
use panoloc::localize;
use panoloc::progress::{Progress, Unit};
use panoloc::search::confidence::{self, Calibration, Sample};
use panoloc::weights;
use serde_json::json;

use super::gallery_args::{GalleryDir, SearchArgs, runtime, top_n};

#[derive(Args)]
pub struct CalibrateArgs {
    #[command(flatten)]
    dir: GalleryDir,
    /// Query CSV, as for `eval`. Use held-out data: never the split you report results on.
    #[arg(long)]
    queries: PathBuf,
    /// Results per query, as the API returns by default (1 to 50).
    #[arg(long, default_value_t = 5, value_parser = top_n)]
    top_n: usize,
    /// Metres within which another panorama counts as the same place.
    #[arg(long, default_value_t = DEFAULT_POSITIVE_DIST_M)]
    positive_dist: f64,
    /// The search and re-ranking the fit is for: a fit applies only to answers ranked the same way.
    #[command(flatten)]
    search: SearchArgs,
    /// Store the fit in the gallery.
    #[arg(long, conflicts_with = "check")]
    write: bool,
    /// Measure the current calibration only.
    #[arg(long)]
    check: bool,
}

pub fn run(args: CalibrateArgs) -> anyhow::Result<()> {
    let queries = eval::read_queries(&args.queries)?;
    if queries.is_empty() {
        bail!("{} lists no queries", args.queries.display());
    }
    let rt = runtime()?;
    let access = if args.write { Access::Write } else { Access::ReadOnly };
    let gallery = rt.block_on(Gallery::open(&args.dir.gallery, access, None))?;
    let snapshot = gallery.snapshot();
    let config = EncoderConfig::from_id(&snapshot.config().encoder)?;
    let encoder = Encoder::load(config, weights::var_builder(config.model, &Device::Cpu)?)?;
    let reranker = args.search.reranker(&*gallery.snapshot())?;
    let ranking = reranker.as_ref().map(|r| r.ranking());
    let params = args.search.params(args.top_n);
    let mut samples = Vec::new();
    let mut without_positive = 0;
    let progress = Progress::new("calibrate", queries.len() as u64, Unit::Items("queries"), true);
    for q in &queries {
        let photo = preprocess::open_image(&q.file, preprocess::DEFAULT_MAX_PIXELS)?;
        // The answers as `localize` ranks them, so the fit reads the features it will be given.
        // A query's excluded panoramas (its source, for `neighbour`) are not answers, as in eval.
        let ranked = localize::rank(&encoder, &snapshot, &photo, &params, reranker.as_ref(), &q.excluded(&snapshot))?;
        let positives = q.positives(&snapshot, args.positive_dist);
        without_positive += usize::from(positives.is_empty());
        for (hit, &margin) in ranked.hits.iter().zip(&ranked.margins) {
            samples.push(Sample {
                score: f64::from(hit.rank_score),
                margin: f64::from(margin),
                correct: positives.contains(&hit.hit.panorama.id),
            });
        }
        progress.inc(1);
    }
    progress.finish();
    let current = rt.block_on(localize::calibration(&gallery, reranker.as_ref()))?;
    let report = |c: &Calibration| {
        let predictions: Vec<(f64, bool)> =
            samples.iter().map(|s| (c.probability(s.score, s.margin), s.correct)).collect();
        let (ece, brier) = confidence::reliability(&predictions, 10);
        json!({"calibration": c, "ece": ece, "brier": brier})
    };
    let mut out = json!({
        "queries": queries.len(),
        "ranking": ranking,
        "queries_without_positive": without_positive,
        "results": samples.len(),
        "correct_results": samples.iter().filter(|s| s.correct).count(),
        "current": current.as_ref().map(report),
    });
    if !args.check {
        let source = format!("panoloc calibrate --queries {}", args.queries.display());
        let fit = Calibration::fit(&samples, confidence::key(&gallery.config(), ranking.as_deref()), source)?;
        out["fit"] = report(&fit);
        if args.write {
            rt.block_on(confidence::store(&gallery, &fit))?;
            out["written"] = json!(true);
        }
    }
    println!("{}", serde_json::to_string_pretty(&out)?);
    Ok(())
}
