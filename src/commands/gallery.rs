//! `panoloc gallery stats|verify|compact|local-features --gallery DIR`, and `panoloc gallery migrate
//! --from SRC --to DST` between a directory and PostgreSQL.

use anyhow::bail;
use candle_core::Device;
use clap::Subcommand;
use panoloc::encoder::{Encoder, EncoderConfig};
use panoloc::gallery::{Access, Gallery};
use panoloc::indexer;
use panoloc::weights;

use super::gallery_args::{GalleryDir, postgres_runtime, runtime};

#[derive(Subcommand)]
pub enum GalleryCommand {
    /// Counts and bytes, as JSON.
    Stats {
        #[command(flatten)]
        dir: GalleryDir,
    },
    /// Check the catalog, segments, graphs and stored images; exit 1 on any problem.
    Verify {
        #[command(flatten)]
        dir: GalleryDir,
        /// First repair what is damaged: graphs rebuilt from their segments, segments from the
        /// stored panoramas (re-encoded), the catalog from the rows SQLite can still read.
        #[arg(long)]
        repair: bool,
        /// Print one JSON object (`ok`, `panoramas`, `problems`, and `repair` when asked) instead of
        /// text; the exit status is the same.
        #[arg(long)]
        json: bool,
    },
    /// Rewrite segments without tombstoned rows and purge deleted panoramas.
    Compact {
        #[command(flatten)]
        dir: GalleryDir,
    },
    /// Store the windows' local features (for `--rerank`) of every panorama that has none, from
    /// the stored images; prints a JSON report.
    LocalFeatures {
        #[command(flatten)]
        dir: GalleryDir,
    },
    /// Copy a gallery between a directory and a postgres:// database, either way (settings,
    /// calibration, panoramas, images, windows, descriptors) into an empty destination; prints a
    /// JSON report.
    Migrate(super::migrate::MigrateArgs),
}

pub fn run(command: GalleryCommand) -> anyhow::Result<()> {
    // A Postgres view's reads wait on a runtime with worker threads (see `panoloc::pgstore::PgView`).
    let rt = match command {
        GalleryCommand::Migrate(_) => postgres_runtime()?,
        _ => runtime()?,
    };
    rt.block_on(async {
        match command {
            GalleryCommand::Stats { dir } => {
                let gallery = Gallery::open(&dir.gallery, Access::ReadOnly, None).await?;
                println!("{}", serde_json::to_string_pretty(&gallery.stats().await?)?);
            }
            GalleryCommand::Verify { dir, repair, json } => {
                let mut repaired = None;
                if repair {
                    // Loaded only when a panorama needs re-encoding.
                    let mut encoder: Option<Encoder> = None;
                    let report = Gallery::repair(&dir.gallery, &mut |request| {
                        if encoder.is_none() {
                            let config = EncoderConfig::from_id(&request.config.encoder)?;
                            encoder = Some(Encoder::load(config, weights::var_builder(config.model, &Device::Cpu)?)?);
                        }
                        indexer::reencode(encoder.as_ref().expect("loaded above"), request)
                    })
                    .await?;
                    if !json {
                        println!("repair: {}", serde_json::to_string(&report)?);
                    }
                    repaired = Some(report);
                }
                let gallery = Gallery::open(&dir.gallery, Access::ReadOnly, None).await?;
                let problems = gallery.verify().await?;
                let panoramas = gallery.snapshot().panorama_count();
                if json {
                    let answer = serde_json::json!({
                        "ok": problems.is_empty(),
                        "panoramas": panoramas,
                        "problems": problems,
                        "repair": repaired,
                    });
                    println!("{answer}");
                } else {
                    for p in &problems {
                        println!("problem: {p}");
                    }
                }
                if !problems.is_empty() {
                    bail!("{} problems in {}", problems.len(), dir.gallery.display());
                }
                if !json {
                    println!("ok: {panoramas} panoramas verified");
                }
            }
            GalleryCommand::Compact { dir } => {
                let gallery = Gallery::open(&dir.gallery, Access::Write, None).await?;
                println!("{}", serde_json::to_string(&gallery.compact().await?)?);
            }
            GalleryCommand::LocalFeatures { dir } => {
                // The writer's lock, so no panorama is added meanwhile without its features.
                let gallery = Gallery::open(&dir.gallery, Access::Write, None).await?;
                let config = EncoderConfig::from_id(&gallery.config().encoder)?;
                let encoder = Encoder::load(config, weights::var_builder(config.model, &Device::Cpu)?)?;
                let report = indexer::local_features(&gallery, &encoder, true).await?;
                println!("{}", serde_json::to_string(&report)?);
            }
            GalleryCommand::Migrate(args) => super::migrate::run(args).await?,
        }
        Ok(())
    })
}
