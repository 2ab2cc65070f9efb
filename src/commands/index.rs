//! `panoloc index --gallery DIR INPUT...` (or `--database-url postgres://...`): add panoramas to a
//! gallery (creating it if needed).

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, bail};
use candle_core::Device;
use clap::Args;
use panoloc::encoder::Encoder;
use panoloc::gallery::{Access, Gallery};
use panoloc::geo::UtmZone;
use panoloc::indexer::{self, IndexFailure, IndexOptions, IndexReport};
use panoloc::pgstore::{PgOptions, PgStore};
use panoloc::weights;

use super::embed::EncoderArgs;
use super::gallery_args::{StoreArgs, WindowArgs, postgres_runtime, runtime};

/// 65,536 windows: 4,096 panoramas of 16 windows, about 330 MB of head at 1280-d.
const BULK_SEAL_THRESHOLD: usize = 1 << 16;

#[derive(Args)]
pub struct IndexArgs {
    #[command(flatten)]
    store: StoreArgs,
    /// Panorama files, folders of them, folders with manifest.csv, or Pitts250k-P2E split folders.
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    #[command(flatten)]
    encoder: EncoderArgs,
    #[command(flatten)]
    windows: WindowArgs,
    /// UTM zone for Pitts250k-style names that do not carry one, e.g. 17T.
    #[arg(long)]
    utm_zone: Option<String>,
    /// Encode band windows from one shared CNN feature map per panorama (CNN encoders only).
    #[arg(long)]
    shared_map: bool,
    /// Seal the head into a new segment whenever it holds this many windows. Bulk indexing seals
    /// in large segments (fewer graphs to search); each costs about 5 KB of RAM per window while open.
    #[arg(long, default_value_t = BULK_SEAL_THRESHOLD)]
    seal_threshold: usize,
    /// Also store each window's local features (64-d int8 patch features, 16 KB a window) for
    /// re-ranking (`--rerank`). DINOv2 encoders only: ignored for the CNNs.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set, value_parser = super::env_bool::parse)]
    local_features: bool,
    /// Print the report as JSON on stdout.
    #[arg(long)]
    json: bool,
}

pub fn run(args: IndexArgs) -> anyhow::Result<()> {
    let encoder_config = args.encoder.config()?;
    let config = args.windows.gallery_config(&encoder_config)?;
    let zone = args.utm_zone.as_deref().map(UtmZone::parse).transpose()?;
    let scan = indexer::scan(&args.inputs, zone)?;
    let rejected: Vec<IndexFailure> = scan.rejected.into_iter().map(IndexFailure::from).collect();
    if scan.panoramas.is_empty() {
        list_failures(&rejected);
        bail!("no panoramas found in the inputs");
    }
    let sources = scan.panoramas;
    let encoder = Arc::new(Encoder::load(encoder_config, weights::var_builder(encoder_config.model, &Device::Cpu)?)?);
    let options = IndexOptions { shared_map: args.shared_map, ..Default::default() };
    if let Some(url) = &args.store.database_url {
        if args.local_features && indexer::has_local_features(&encoder) {
            tracing::warn!("local features are kept beside a gallery directory; a Postgres gallery is not re-ranked");
        }
        return postgres_runtime()?.block_on(async {
            let store = PgStore::open(url, Some(&config), &PgOptions::default()).await?;
            let mut report = indexer::index(&store, encoder, sources, options, None).await?;
            report.failed.extend(rejected);
            print_report(&args, &report)
        });
    }
    let gallery_dir = &args.store.dir.gallery;
    let created = !Gallery::exists(gallery_dir);
    runtime()?.block_on(async {
        let mut gallery = Gallery::open(gallery_dir, Access::Write, Some(&config)).await?;
        gallery.set_seal_threshold(args.seal_threshold);
        let local = match args.local_features && indexer::has_local_features(&encoder) {
            true => Some(indexer::local_store(gallery_dir, &encoder)?),
            false => None,
        };
        let mut report = indexer::index(&gallery, encoder, sources, options, local).await?;
        report.failed.extend(rejected);
        let discarded = created && report.added == 0;
        if discarded {
            gallery.discard_empty().await?;
        } else {
            // Fold this run's seals into the few large segments the merge policy keeps.
            let merges = gallery.merge_until_settled().await.context("merging the new segments")?;
            if merges > 0 {
                tracing::info!(merges, "segments merged");
            }
            gallery.close().await;
        }
        if discarded {
            print_report(&args, &report).ok();
            bail!("nothing could be indexed, so no gallery was created at {}", gallery_dir.display());
        }
        print_report(&args, &report)
    })
}

/// The report on stdout (`--json`) and stderr; an error when any input failed.
fn print_report(args: &IndexArgs, report: &IndexReport) -> anyhow::Result<()> {
    if args.json {
        println!("{}", serde_json::to_string(report)?);
    }
    eprintln!(
        "indexed {} panoramas ({} windows) into {} in {:.1} s ({:.1} panoramas/min); {} already there, {} failed",
        report.added,
        report.windows,
        args.store.describe(),
        report.seconds,
        report.added as f64 / report.seconds.max(1e-9) * 60.0,
        report.skipped_duplicates,
        report.failed.len()
    );
    list_failures(&report.failed);
    if !report.failed.is_empty() {
        bail!("{} of the inputs could not be indexed", report.failed.len());
    }
    Ok(())
}

/// Each failure once, at the end of the run.
fn list_failures(failures: &[IndexFailure]) {
    for failure in failures {
        eprintln!("  failed: {failure}");
    }
}
