//! `panoloc gallery stats|verify|compact --gallery DIR`.

use anyhow::bail;
use candle_core::Device;
use clap::Subcommand;
use panoloc::encoder::{Encoder, EncoderConfig};
use panoloc::gallery::{Access, Gallery};
use panoloc::indexer;

use super::gallery_args::{GalleryDir, runtime};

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
}

pub fn run(command: GalleryCommand) -> anyhow::Result<()> {
    runtime()?.block_on(async {
        match command {
            GalleryCommand::Stats { dir } => {
                let gallery = Gallery::open(&dir.gallery, Access::ReadOnly, None).await?;
                println!("{}", serde_json::to_string_pretty(&gallery.stats().await?)?);
            }
            GalleryCommand::Verify { dir, repair } => {
                if repair {
                    // Loaded only when a panorama needs re-encoding.
                    let mut encoder: Option<Encoder> = None;
                    let report = Gallery::repair(&dir.gallery, &mut |request| {
                        if encoder.is_none() {
                            let config = EncoderConfig::from_id(&request.config.encoder)?;
                            encoder = Some(Encoder::load(config, &Device::Cpu)?);
                        }
                        indexer::reencode(encoder.as_ref().expect("loaded above"), request)
                    })
                    .await?;
                    println!("repair: {}", serde_json::to_string(&report)?);
                }
                let gallery = Gallery::open(&dir.gallery, Access::ReadOnly, None).await?;
                let problems = gallery.verify().await?;
                for p in &problems {
                    println!("problem: {p}");
                }
                if !problems.is_empty() {
                    bail!("{} problems in {}", problems.len(), dir.gallery.display());
                }
                println!("ok: {} panoramas verified", gallery.snapshot().panorama_count());
            }
            GalleryCommand::Compact { dir } => {
                let gallery = Gallery::open(&dir.gallery, Access::Write, None).await?;
                println!("{}", serde_json::to_string(&gallery.compact().await?)?);
            }
            GalleryCommand::LocalFeatures { dir } => {
                // The writer's lock, so no panorama is added meanwhile without its features.
                let gallery = Gallery::open(&dir.gallery, Access::Write, None).await?;
                let config = EncoderConfig::from_id(&gallery.config().encoder)?;
                let encoder = Encoder::load(config, &Device::Cpu)?;
                let report = indexer::local_features(&gallery, &encoder, true)?;
                println!("{}", serde_json::to_string(&report)?);
            }
        }
        Ok(())
    })
}
