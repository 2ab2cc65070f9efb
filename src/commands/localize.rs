//! `panoloc localize --gallery DIR IMAGE...` (or `--database-url postgres://...`): the top panoramas
//! for each photo.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use candle_core::Device;
use clap::Args;
use panoloc::encoder::{Encoder, EncoderConfig, preprocess};
use panoloc::gallery::{Access, Gallery, Store, StoreView};
use panoloc::localize::{self, LocalizeResponse};
use panoloc::pgstore::{PgOptions, PgStore};
use panoloc::photo_exif::PhotoExif;
use panoloc::rerank::Reranker;
use panoloc::search::{GpsPrior, SearchParams};
use panoloc::weights;

use super::embed::HeadArg;
use super::gallery_args::{SearchArgs, StoreArgs, postgres_runtime, runtime, top_n};

#[derive(Args)]
pub struct LocalizeArgs {
    #[command(flatten)]
    store: StoreArgs,
    /// Photos to localize (JPEG, PNG or WebP).
    #[arg(required = true)]
    images: Vec<PathBuf>,
    /// Panoramas to list for each photo (1 to 50).
    #[arg(long, default_value_t = 5, value_parser = top_n)]
    top_n: usize,
    /// Print a JSON array, one `POST /v1/localize` answer per image, in input order.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    search: SearchArgs,
    #[command(flatten)]
    head: HeadArg,
    /// GPS prior: only panoramas within --radius-m of --lat/--lon.
    #[arg(long, requires_all = ["lon", "radius_m"])]
    lat: Option<f64>,
    /// GPS prior longitude (with --lat and --radius-m).
    #[arg(long, requires_all = ["lat", "radius_m"])]
    lon: Option<f64>,
    /// GPS prior radius in metres (with --lat and --lon).
    #[arg(long, requires_all = ["lat", "lon"])]
    radius_m: Option<f64>,
}

pub fn run(args: LocalizeArgs) -> anyhow::Result<()> {
    let prior = match (args.lat, args.lon, args.radius_m) {
        (Some(lat), Some(lon), Some(radius_m)) => Some(GpsPrior { lat, lon, radius_m }),
        _ => None,
    };
    let params = SearchParams { prior, ..args.search.params(args.top_n) };
    if let Some(url) = &args.store.database_url {
        let rt = postgres_runtime()?;
        let store = rt.block_on(PgStore::open(url, None, &PgOptions::default()))?;
        let reranker = args.search.reranker(&*store.snapshot())?;
        return localize_all(&args, &params, &rt, &store, reranker);
    }
    let rt = runtime()?;
    let gallery = rt.block_on(Gallery::open(&args.store.dir.gallery, Access::ReadOnly, None))?;
    let reranker = args.search.reranker(&*gallery.snapshot())?;
    localize_all(&args, &params, &rt, &gallery, reranker)
}

/// Every photo of `args` against `store`, printed as text or JSON.
fn localize_all(
    args: &LocalizeArgs,
    params: &SearchParams,
    rt: &tokio::runtime::Runtime,
    store: &impl Store,
    reranker: Option<Reranker>,
) -> anyhow::Result<()> {
    let snapshot = store.snapshot();
    let calibration = rt.block_on(localize::calibration(store, reranker.as_ref()))?;
    args.head.check_gallery(&snapshot.config().encoder)?;
    let config = EncoderConfig::from_id(&snapshot.config().encoder)?;
    let encoder = Encoder::load(config, weights::var_builder(config.model, &Device::Cpu)?)?;
    let mut answers: Vec<LocalizeResponse> = Vec::with_capacity(args.images.len());
    for path in &args.images {
        let start = Instant::now();
        let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        let photo = preprocess::decode_image(&bytes, preprocess::DEFAULT_MAX_PIXELS)
            .with_context(|| format!("decoding {}", path.display()))?;
        let decode_ms = start.elapsed().as_secs_f64() * 1e3;
        let answer = localize::localize(
            &encoder,
            &snapshot,
            &photo,
            &PhotoExif::read(&bytes),
            params,
            reranker.as_ref(),
            calibration.as_ref(),
            decode_ms,
        )?;
        if !args.json {
            print_answer(path, &answer);
        }
        answers.push(answer);
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&answers)?);
    }
    Ok(())
}

fn print_answer(path: &std::path::Path, answer: &LocalizeResponse) {
    println!(
        "{}  (encode {:.0} ms, search {:.1} ms)",
        path.display(),
        answer.timing_ms.encode,
        answer.timing_ms.search
    );
    for r in &answer.results {
        let place = match (r.lat, r.lon) {
            (Some(lat), Some(lon)) => format!("{lat:.6},{lon:.6}"),
            _ => "no position".into(),
        };
        // One direction: the compass heading of the refined yaw, as the JSON answer's
        // `window.heading_deg`; the refined yaw itself when the panorama has no heading.
        let direction = match r.window.heading_deg {
            Some(h) => format!("heading {h:.0}°"),
            None => format!("{:.0}° from the panorama's left edge (no heading)", r.yaw_deg),
        };
        let confidence = r.confidence.map_or_else(|| "confidence n/a".to_string(), |c| format!("confidence {c:.2}"));
        println!(
            "  {}. panorama {} {}  {confidence}  score {:.3}  {direction}  window {}  [{place}]",
            r.rank,
            r.panorama_id,
            r.external_id.as_deref().unwrap_or(""),
            r.score,
            r.window.index,
        );
    }
}
