//! `panoloc vocab fit`: fits a VLAD vocabulary (spherical k-means) on gallery windows' patch
//! features and writes it as a pinned table.

use std::path::PathBuf;

use anyhow::bail;
use candle_core::Device;
use clap::{Args, Subcommand};
use panoloc::encoder::vlad::{self, Vocabulary, VocabularyInfo};
use panoloc::encoder::whiten::Whitening;
use panoloc::encoder::{Encoder, ProjectionKind};
use panoloc::indexer;
use panoloc::weights;

use super::embed::EncoderArgs;
use super::gallery_args::WindowArgs;

#[derive(Subcommand)]
pub enum VocabCommand {
    /// Fit a vocabulary on the patch features of panoramas' windows (use the training split).
    Fit(FitArgs),
    /// Fit a PCA-whitening on the descriptors of panoramas' windows (use the training split).
    Whiten(WhitenArgs),
}

#[derive(Args)]
pub struct WhitenArgs {
    /// Panoramas: a manifest CSV, a folder, or files (as `index` takes them).
    #[arg(long, required = true, num_args = 1..)]
    panoramas: Vec<PathBuf>,
    /// Use the first N panoramas (their windows are the samples; dims must be below their count).
    #[arg(long, default_value_t = 50)]
    limit: usize,
    /// Output dimensions.
    #[arg(long, default_value_t = 512)]
    dims: usize,
    /// Each axis is scaled by variance^(-power/2): 1 whitens, 0 is plain PCA.
    #[arg(long, default_value_t = 1.0)]
    power: f64,
    /// Where the whitening is written (it is also installed into $PANOLOC_HOME/tables).
    #[arg(long)]
    out: PathBuf,
    /// Print one JSON object (the file, the flag that names it, its hash, what it was fitted on).
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    encoder: EncoderArgs,
    #[command(flatten)]
    windows: WindowArgs,
}

#[derive(Args)]
pub struct FitArgs {
    /// Panoramas: a manifest CSV, a folder, or files (as `index` takes them).
    #[arg(long, required = true, num_args = 1..)]
    panoramas: Vec<PathBuf>,
    /// Use the first N panoramas.
    #[arg(long, default_value_t = 50)]
    limit: usize,
    /// Centres.
    #[arg(short = 'k', long = "centres", default_value_t = 32)]
    k: usize,
    /// Patch features drawn from each window (a 224-px window has 256).
    #[arg(long, default_value_t = 64)]
    per_window: usize,
    /// k-means iterations.
    #[arg(long, default_value_t = 50)]
    iterations: usize,
    /// Seed of the sampling and of k-means.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Where the vocabulary is written (it is also installed into $PANOLOC_HOME/tables).
    #[arg(long)]
    out: PathBuf,
    /// Print one JSON object (the file, the flag that names it, its hash, what it was fitted on).
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    encoder: EncoderArgs,
    #[command(flatten)]
    windows: WindowArgs,
}

pub fn run(command: VocabCommand) -> anyhow::Result<()> {
    match command {
        VocabCommand::Fit(args) => fit(args),
        VocabCommand::Whiten(args) => whiten(args),
    }
}

fn whiten(args: WhitenArgs) -> anyhow::Result<()> {
    let config = args.encoder.config()?;
    if config.whiten.is_some() {
        bail!("a whitening is fitted on unwhitened descriptors; leave --whiten out");
    }
    let windows = args.windows.gallery_config(&config)?.windows;
    let mut sources = indexer::discover(&args.panoramas, None)?;
    sources.truncate(args.limit);
    let encoder = Encoder::load(config, weights::var_builder(config.model, &Device::Cpu)?)?;
    let started = std::time::Instant::now();
    let bytes = indexer::fit::fit_whitening(&encoder, &windows, &sources, args.dims, args.power)?;
    panoloc::durable::write_atomic(&args.out, |file| Ok(std::io::Write::write_all(file, &bytes)?))?;
    let whitening = Whitening::install(ProjectionKind::Pca, &args.out)?;
    eprintln!("{} in {:.1} s", whitening.info.fitted_with, started.elapsed().as_secs_f64());
    if args.json {
        let answer = serde_json::json!({
            "file": args.out, "hash": whitening.hash.to_string(), "dims": whitening.out_dim,
            "flag": format!("--whiten {}", args.out.display()), "input": whitening.info.input, "fitted_with": whitening.info.fitted_with,
        });
        println!("{answer}");
    } else {
        println!("{}  +pca{}-{}  {}", args.out.display(), whitening.out_dim, whitening.hash, whitening.info.input);
    }
    Ok(())
}

fn fit(args: FitArgs) -> anyhow::Result<()> {
    let config = args.encoder.patch_feature_config()?;
    let windows = args.windows.gallery_config(&config)?.windows;
    let mut sources = indexer::discover(&args.panoramas, None)?;
    sources.truncate(args.limit);
    if sources.is_empty() {
        bail!("no panoramas found");
    }
    let encoder = Encoder::load(config, weights::var_builder(config.model, &Device::Cpu)?)?;
    let started = std::time::Instant::now();
    let (sample, dim) = indexer::fit::sample_patch_features(&encoder, &windows, &sources, args.per_window, args.seed)?;
    let points = sample.len() / dim;
    let sampled_s = started.elapsed().as_secs_f64();
    let centres = vlad::spherical_kmeans(&sample, dim, args.k, args.iterations, args.seed)?;
    let info = VocabularyInfo {
        readout: config.readout(),
        fitted_with: format!(
            "spherical k-means k={} iterations={} seed={}; {} points: {} per window of {} panoramas, windows {:?}, input {}x{}{}",
            args.k,
            args.iterations,
            args.seed,
            points,
            args.per_window,
            sources.len(),
            windows,
            config.preprocess.width,
            config.preprocess.height,
            if config.preprocess.center_crop { "+crop" } else { "" },
        ),
    };
    let bytes = Vocabulary::to_bytes(&centres, args.k, &info)?;
    panoloc::durable::write_atomic(&args.out, |file| Ok(std::io::Write::write_all(file, &bytes)?))?;
    let vocab = Vocabulary::install(&args.out)?;
    eprintln!(
        "fitted {} centres on {points} patch features of {} panoramas ({sampled_s:.1} s to sample, {:.1} s in all)",
        args.k,
        sources.len(),
        started.elapsed().as_secs_f64()
    );
    if args.json {
        let answer = serde_json::json!({
            "file": args.out, "hash": vocab.hash.to_string(), "centres": vocab.k,
            "flag": format!("--aggregator vlad{}-{}", vocab.k, vocab.hash), "readout": info.readout,
            "fitted_with": info.fitted_with,
        });
        println!("{answer}");
    } else {
        println!("{}  --aggregator vlad{}-{}  {}", args.out.display(), vocab.k, vocab.hash, info.readout);
    }
    Ok(())
}
