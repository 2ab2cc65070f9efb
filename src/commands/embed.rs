//! `panoloc embed IMAGE...`: descriptors for images, as JSON lines or an .npy matrix.

use std::path::PathBuf;

use anyhow::{Context, bail};
use candle_core::{Device, Tensor};
use clap::{Args, ValueEnum};
use panoloc::encoder::{Aggregator, Encoder, EncoderConfig, Facet, WhitenRef, preprocess, vlad};
use panoloc::weights::ModelKind;
use serde::Serialize;

#[derive(Args)]
pub struct EmbedArgs {
    /// Images to encode (JPEG or PNG).
    #[arg(required = true)]
    images: Vec<PathBuf>,
    #[command(flatten)]
    encoder: EncoderArgs,
    #[arg(long, value_enum, default_value_t = Format::Json)]
    format: Format,
    /// Where `--format npy` writes the [N, dim] float32 matrix.
    #[arg(long, default_value = "descriptors.npy")]
    out: PathBuf,
    /// Images per forward pass.
    #[arg(long, default_value_t = 16)]
    batch: usize,
}

/// The encoder flags shared by every command that encodes images.
#[derive(Args, Clone)]
pub struct EncoderArgs {
    /// dinov2-s14, mobilenetv2 or efficientnet-lite0.
    #[arg(long, default_value = "mobilenetv2", env = "PANOLOC_MODEL")]
    pub model: String,
    /// mean, gem, cls, cls+gem or vlad (vladK for K centres, 32 by default; transformers only);
    /// default: the model's best (mean for CNNs, gem for DINOv2).
    #[arg(long)]
    pub aggregator: Option<String>,
    /// Transformer block to read from (1-12); default 8 for DINOv2. 0 means the final layer.
    #[arg(long)]
    pub block: Option<usize>,
    /// Transformers: `token` (the block's output tokens) or `value` (the attention's value
    /// projection inside the block, AnyLoc's value facet).
    #[arg(long, default_value = "token")]
    pub facet: String,
    /// VLAD's vocabulary file (from `panoloc vocab fit`); default: the one that ships for the
    /// readout and K. It is copied into $PANOLOC_HOME/tables, where galleries find it by hash.
    #[arg(long)]
    pub vocab: Option<PathBuf>,
    /// A PCA-whitening file (from `panoloc vocab whiten`) applied after the aggregator; it is
    /// copied into $PANOLOC_HOME/tables like a vocabulary.
    #[arg(long)]
    pub whiten: Option<PathBuf>,
    /// Model input size, WxH.
    #[arg(long, default_value = "224x224")]
    pub size: String,
    /// Crop the centre to the input's aspect instead of stretching the whole image (the default:
    /// it measured R@1 97.3 against 94.5 stretched; see docs/RESULTS.md). `--center-crop false` stretches.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub center_crop: bool,
}

impl EncoderArgs {
    pub fn config(&self) -> anyhow::Result<EncoderConfig> {
        let model = ModelKind::from_name(&self.model)?;
        let mut config = EncoderConfig::default_for(model);
        if let Some(block) = self.block {
            config.block = (block != 0).then_some(block);
        }
        config.facet = Facet::parse(&self.facet)?;
        if let Some(name) = &self.aggregator {
            // `vlad` / `vlad32` choose the vocabulary (--vocab, or the one that ships);
            // `vlad32-1a2b3c4d` names one by hash.
            let vlad_k = name.strip_prefix("vlad").filter(|rest| !rest.contains('-'));
            config.aggregator = match vlad_k {
                Some(k) => {
                    let k = if k.is_empty() { 32 } else { k.parse().context("--aggregator vladK")? };
                    let vocab = vlad::choose(&config.readout(), k, self.vocab.as_deref())?;
                    Aggregator::Vlad { k, vocab: vocab.hash }
                }
                None => Aggregator::parse(name)?,
            };
        }
        if self.vocab.is_some() && !matches!(config.aggregator, Aggregator::Vlad { .. }) {
            bail!("--vocab needs --aggregator vlad");
        }
        if let Some(path) = &self.whiten {
            let whitening = panoloc::encoder::whiten::Whitening::install(path)?;
            config.whiten = Some(WhitenRef { dims: whitening.out_dim, hash: whitening.hash });
        }
        let (w, h) = self.size.split_once('x').context("--size must look like 224x224")?;
        config.preprocess.width = w.parse().context("--size width")?;
        config.preprocess.height = h.parse().context("--size height")?;
        config.preprocess.center_crop = self.center_crop;
        config.validate()?;
        Ok(config)
    }
}

#[derive(Clone, Copy, ValueEnum)]
enum Format {
    /// One JSON object per image on its own line, in input order.
    Json,
    /// A float32 [N, dim] matrix in numpy's .npy format, rows in input order.
    Npy,
}

#[derive(Serialize)]
struct JsonLine<'a> {
    file: String,
    encoder: &'a str,
    descriptor: &'a [f32],
}

pub fn run(args: EmbedArgs) -> anyhow::Result<()> {
    if args.batch == 0 {
        bail!("--batch must be at least 1");
    }
    let encoder = Encoder::load(args.encoder.config()?, &Device::Cpu)?;
    let mut rows = Vec::with_capacity(args.images.len());
    for paths in args.images.chunks(args.batch) {
        let images = paths
            .iter()
            .map(|p| preprocess::open_image(p, preprocess::DEFAULT_MAX_PIXELS))
            .collect::<anyhow::Result<Vec<_>>>()?;
        let descriptors = encoder.encode_images(&images)?;
        for (path, d) in paths.iter().zip(descriptors) {
            if let Format::Json = args.format {
                let line = JsonLine { file: path.display().to_string(), encoder: &d.encoder.0, descriptor: &d.values };
                println!("{}", serde_json::to_string(&line)?);
            }
            rows.push(d.values);
        }
    }
    if let Format::Npy = args.format {
        let n = rows.len();
        let matrix = Tensor::from_vec(rows.concat(), (n, encoder.dim()), &Device::Cpu)?;
        matrix.write_npy(&args.out).with_context(|| format!("writing {}", args.out.display()))?;
        eprintln!("wrote {n} x {} descriptors ({}) to {}", encoder.dim(), encoder.id(), args.out.display());
    }
    Ok(())
}
