//! `panoloc index --gallery DIR INPUT...` (or `--database-url postgres://...`): add panoramas to a
//! gallery (creating it if needed).

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, bail};
use candle_core::Device;
use clap::Args;
use panoloc::encoder::whiten::Whitening;
use panoloc::encoder::{Encoder, EncoderConfig, ProjectionKind};
use panoloc::gallery::{Access, Gallery};
use panoloc::geo::UtmZone;
use panoloc::indexer::{self, IndexFailure, IndexOptions, IndexReport, SourcePanorama};
use panoloc::pgstore::{PgOptions, PgStore};
use panoloc::weights;
use panoloc::windows::WindowConfig;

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
    /// Reduce the descriptors to D dimensions with a PCA-whitening fitted, when this run creates
    /// the gallery, on the windows of its first panoramas. The gallery's encoder id names the table
    /// by hash (`+pcaD-hash`, installed into $PANOLOC_HOME/tables), so its queries are reduced the
    /// same way; a gallery created with `--reduce D` keeps its table when more is indexed.
    #[arg(long, value_name = "D")]
    reduce: Option<usize>,
    /// How far `--reduce` whitens: each axis is scaled by variance^(-power/2); 1 whitens, 0 is
    /// plain PCA. 0.5 was best on the odd split (docs/RESULTS.md, "Whitenings fitted when a gallery
    /// is created").
    #[arg(long, default_value_t = 0.5, requires = "reduce")]
    reduce_power: f64,
    /// About how many windows `--reduce` fits on, taken whole panoramas at a time from the first
    /// inputs (more than D; the fit's cost grows with the cube of this number).
    #[arg(long, default_value_t = 1024, requires = "reduce")]
    reduce_sample: usize,
    /// Print the report as JSON on stdout.
    #[arg(long)]
    json: bool,
}

pub fn run(args: IndexArgs) -> anyhow::Result<()> {
    let mut encoder_config = args.encoder.config()?;
    let zone = args.utm_zone.as_deref().map(UtmZone::parse).transpose()?;
    let scan = indexer::scan(&args.inputs, zone)?;
    let rejected: Vec<IndexFailure> = scan.rejected.into_iter().map(IndexFailure::from).collect();
    if scan.panoramas.is_empty() {
        list_failures(&rejected);
        bail!("no panoramas found in the inputs");
    }
    let sources = scan.panoramas;
    if let Some(dims) = args.reduce {
        let windows = args.windows.gallery_config(&encoder_config)?.windows;
        encoder_config = reduced_encoder(&args, encoder_config, &windows, &sources, dims)?;
    }
    let config = args.windows.gallery_config(&encoder_config)?;
    let encoder = Arc::new(Encoder::load(encoder_config, weights::var_builder(encoder_config.model, &Device::Cpu)?)?);
    let options = IndexOptions { shared_map: args.shared_map, ..Default::default() };
    let local = match args.local_features && indexer::has_local_features(&encoder) {
        true => Some(indexer::local_codec(&encoder)?),
        false => None,
    };
    if let Some(url) = &args.store.database_url {
        return postgres_runtime()?.block_on(async {
            let store = PgStore::open(url, Some(&config), &PgOptions::default()).await?;
            let mut report = indexer::index(&store, encoder, sources, options, local).await?;
            report.failed.extend(rejected);
            print_report(&args, &report)
        });
    }
    let gallery_dir = &args.store.dir.gallery;
    let created = !Gallery::exists(gallery_dir);
    runtime()?.block_on(async {
        let mut gallery = Gallery::open(gallery_dir, Access::Write, Some(&config)).await?;
        gallery.set_seal_threshold(args.seal_threshold);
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

/// `--reduce D`: the encoder followed by the gallery's PCA-whitening to D dimensions. A gallery
/// that exists keeps the one it was created with (the same encoder, reduced to D); for a new one it
/// is fitted here on the windows of the first panoramas, which are encoded again when indexed.
fn reduced_encoder(
    args: &IndexArgs,
    base: EncoderConfig,
    windows: &WindowConfig,
    sources: &[SourcePanorama],
    dims: usize,
) -> anyhow::Result<EncoderConfig> {
    if base.whiten.is_some() {
        bail!("--reduce fits the gallery's own whitening; leave out --whiten and --head");
    }
    if args.store.database_url.is_some() {
        bail!(
            "--reduce is for gallery directories; for Postgres fit one with `panoloc vocab whiten` and pass --whiten"
        );
    }
    let dir = &args.store.dir.gallery;
    if Gallery::exists(dir) {
        let existing = runtime()?.block_on(Gallery::stored_config(dir))?.encoder;
        let kept = EncoderConfig::from_id(&existing)?;
        return match kept.whiten {
            Some(table)
                if table.kind == ProjectionKind::Pca
                    && table.dims == dims
                    && EncoderConfig { whiten: None, ..kept } == base =>
            {
                Ok(kept)
            }
            _ => bail!(
                "{} holds descriptors of {}, not of {} reduced to {dims}; index into it without --reduce \
                 and with its encoder, or into a new gallery",
                dir.display(),
                existing.0,
                base.id().0
            ),
        };
    }
    let per_panorama = (windows.count as usize * windows.bank_count()).max(1);
    let fit_on = &sources[..args.reduce_sample.div_ceil(per_panorama).min(sources.len())];
    tracing::info!(dims, power = args.reduce_power, panoramas = fit_on.len(), "fitting the gallery's whitening");
    let started = std::time::Instant::now();
    let encoder = Encoder::load(base, weights::var_builder(base.model, &Device::Cpu)?)?;
    let bytes = indexer::fit::fit_whitening(&encoder, windows, fit_on, dims, args.reduce_power)
        .context("fitting --reduce's whitening")?;
    let whitening = Whitening::install_bytes(ProjectionKind::Pca, &bytes)?;
    eprintln!(
        "reduced to +pca{dims}-{}: {} in {:.1} s",
        whitening.hash,
        whitening.info.fitted_with,
        started.elapsed().as_secs_f64()
    );
    Ok(EncoderConfig { whiten: Some(whitening.reference(ProjectionKind::Pca)), ..base })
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
