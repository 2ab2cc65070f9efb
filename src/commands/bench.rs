//! `panoloc bench encoder`: milliseconds per crop and achieved GFLOP/s, per model and batch.
//! (`panoloc bench search` lives in `bench_search`.)

use std::time::{Duration, Instant};

use candle_core::{DType, Device, Tensor};
use clap::{Args, Subcommand};
use panoloc::encoder::{Encoder, EncoderConfig};
use panoloc::weights::{self, ModelKind};
use serde::Serialize;

use super::embed::{Readout, parse_readout};

#[derive(Subcommand)]
pub enum BenchCommand {
    /// Time the encoders' forward pass (backbone + aggregation) on a fixed random batch.
    Encoder(EncoderBenchArgs),
    /// Query latency and bytes per window on synthetic galleries of 10^4.. windows.
    Search(super::bench_search::SearchBenchArgs),
    /// The embedded store and PostgreSQL + pgvector on the same synthetic gallery and queries:
    /// load rate, ANN latency p50/p99, top-10 agreement with exact search.
    Stores(super::bench_stores::StoresBenchArgs),
    /// The GPS prior over PostgreSQL both ways: the view's in-memory grid against a WHERE clause on
    /// the indexed coordinates, their agreement, and what the view costs to load and hold.
    Prior(super::bench_prior::PriorBenchArgs),
    /// Load on `POST /v1/localize` of a running (or self-started) server: closed-loop QPS and
    /// p50/p99, then the shedding at a multiple of the sustained rate, and the recovery.
    Http(super::bench_http::HttpBenchArgs),
}

#[derive(Args)]
pub struct EncoderBenchArgs {
    /// Models to time; default all.
    #[arg(long)]
    model: Vec<String>,
    /// Batch sizes to time.
    #[arg(long, default_values_t = [1usize, 24])]
    batch: Vec<usize>,
    /// Transformers only: the readout block, 1..=12, or `final`; default the model's default (8).
    #[arg(long, value_parser = parse_readout)]
    block: Option<Readout>,
    /// Square input side in pixels.
    #[arg(long, default_value_t = 224)]
    size: u32,
    /// Minimum measured time per (model, batch), after one warm-up pass.
    #[arg(long, default_value_t = 3.0)]
    seconds: f64,
    /// Also print each figure as a JSON line `{"model","batch","ms_per_crop","gflops"}`.
    #[arg(long)]
    json: bool,
}

#[derive(Serialize)]
struct Figure<'a> {
    model: &'a str,
    batch: usize,
    ms_per_crop: f64,
    gflops: f64,
}

pub fn run(command: BenchCommand) -> anyhow::Result<()> {
    let args = match command {
        BenchCommand::Encoder(args) => args,
        BenchCommand::Search(args) => return super::bench_search::run(args),
        BenchCommand::Http(args) => return super::bench_http::run(args),
        BenchCommand::Stores(args) => return super::bench_stores::run(args),
        BenchCommand::Prior(args) => return super::bench_prior::run(args),
    };
    let models = if args.model.is_empty() {
        ModelKind::ALL.to_vec()
    } else {
        args.model.iter().map(|m| ModelKind::from_name(m)).collect::<anyhow::Result<_>>()?
    };
    let threads = candle_core::utils::get_num_threads();
    println!("# encoder forward pass, {0}x{0} input, {threads} threads, avx512: {1}", args.size, has_avx512());
    println!("{:<20} {:>6} {:>12} {:>10}", "model", "batch", "ms/crop", "GFLOP/s");
    for model in models {
        let mut config = EncoderConfig::default_for(model);
        if let (Some(Readout(block)), ModelKind::Dinov2S14) = (args.block, model) {
            config.block = block;
        }
        config.preprocess.width = args.size;
        config.preprocess.height = args.size;
        let encoder = Encoder::load(config, weights::var_builder(config.model, &Device::Cpu)?)?;
        let gflop_per_crop = nominal_gflop(config, args.size);
        for &batch in &args.batch {
            let input = Tensor::randn(0f32, 1.0, (batch, 3, args.size as usize, args.size as usize), &Device::Cpu)?
                .to_dtype(DType::F32)?;
            let per_pass = time_passes(&encoder, &input, Duration::from_secs_f64(args.seconds))?;
            let ms_per_crop = per_pass.as_secs_f64() * 1e3 / batch as f64;
            let gflops = gflop_per_crop / (ms_per_crop / 1e3);
            println!("{:<20} {:>6} {:>12.2} {:>10.1}", encoder.id().0, batch, ms_per_crop, gflops);
            if args.json {
                let figure = Figure { model: model.name(), batch, ms_per_crop, gflops };
                println!("{}", serde_json::to_string(&figure)?);
            }
        }
    }
    Ok(())
}

/// Mean time of one forward pass: one warm-up, then passes until `budget` is spent (at least 3).
fn time_passes(encoder: &Encoder, input: &Tensor, budget: Duration) -> anyhow::Result<Duration> {
    encoder.encode_tensor(input)?;
    let start = Instant::now();
    let mut passes = 0u32;
    while passes < 3 || start.elapsed() < budget {
        encoder.encode_tensor(input)?.to_vec2::<f32>()?;
        passes += 1;
    }
    Ok(start.elapsed() / passes)
}

/// Multiply-adds counted as two FLOPs, for the network actually run.
///
/// DINOv2 is counted exactly from its shapes (up to the readout block). The CNNs use their
/// published 224-px multiply-add counts (MobileNetV2 1.0: 300 M; EfficientNet-Lite0: 385 M
/// without the classifier), scaled by pixel count.
fn nominal_gflop(config: EncoderConfig, size: u32) -> f64 {
    let area = (size as f64 / 224.0).powi(2);
    let macs = match config.model {
        ModelKind::Dinov2S14 => {
            let (d, patches) = (384.0, (size as f64 / 14.0).floor().powi(2));
            let n = patches + 1.0;
            let blocks = config.block.unwrap_or(12) as f64;
            let per_block = 12.0 * n * d * d + 2.0 * n * n * d;
            patches * d * (3.0 * 14.0 * 14.0) + blocks * per_block
        }
        ModelKind::MobileNetV2 => 300e6 * area,
        ModelKind::EfficientNetLite0 => 385e6 * area,
    };
    2.0 * macs / 1e9
}

fn has_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}
