//! `panoloc embed IMAGE...`: descriptors for images, as JSON lines or an .npy matrix.

use std::path::PathBuf;

use anyhow::{Context, bail};
use candle_core::{Device, Tensor};
use clap::{Args, ValueEnum};
use panoloc::encoder::trained::Trained;
use panoloc::encoder::whiten::Whitening;
use panoloc::encoder::{Aggregator, Encoder, EncoderConfig, EncoderId, Facet, ProjectionKind, preprocess, vlad};
use panoloc::weights::{self, ModelKind};
use serde::Serialize;

#[derive(Args)]
pub struct EmbedArgs {
    /// Images to encode (JPEG or PNG).
    #[arg(required = true)]
    images: Vec<PathBuf>,
    #[command(flatten)]
    encoder: EncoderArgs,
    /// json: one object per line on stdout; npy: an [N, dim] float32 matrix in --out.
    #[arg(long, value_enum, default_value_t = Format::Json)]
    format: Format,
    /// Where `--format npy` writes the [N, dim] float32 matrix.
    #[arg(long, default_value = "descriptors.npy")]
    out: PathBuf,
    /// Images per forward pass.
    #[arg(long, default_value_t = 16)]
    batch: usize,
}

/// The encoder flags shared by every command that encodes images. With none of them, the
/// product default ([`EncoderConfig::product_default`]).
#[derive(Args, Clone)]
pub struct EncoderArgs {
    /// dinov2-s14 (the default), mobilenetv2 or efficientnet-lite0.
    #[arg(long, env = "PANOLOC_MODEL")]
    pub model: Option<String>,
    /// mean, gem, cls, cls+gem or vlad (vladK for K centres, 32 by default; transformers only);
    /// default: the model's best (vlad for DINOv2, mean for the CNNs).
    #[arg(long)]
    pub aggregator: Option<String>,
    /// Transformer block to read from (1-12), or `final` (after the last block and its norm);
    /// default 7 for VLAD, 8 for DINOv2's other aggregators.
    #[arg(long, value_parser = parse_readout)]
    pub block: Option<Readout>,
    /// Transformers: `token` (the block's output tokens) or `value` (the attention's value
    /// projection inside the block, AnyLoc's value facet); default value for VLAD, else token.
    #[arg(long)]
    pub facet: Option<String>,
    /// VLAD's vocabulary file (from `panoloc vocab fit`); default: the one that ships for the
    /// readout and K. It is copied into $PANOLOC_HOME/tables, where galleries find it by hash.
    #[arg(long)]
    pub vocab: Option<PathBuf>,
    /// A PCA-whitening file (from `panoloc vocab whiten`) applied after the aggregator; it is
    /// copied into $PANOLOC_HOME/tables like a vocabulary.
    #[arg(long, conflicts_with = "head")]
    pub whiten: Option<PathBuf>,
    #[command(flatten)]
    pub head: HeadArg,
    /// Model input size, WxH.
    #[arg(long, default_value = "224x224")]
    pub size: String,
    /// Crop the centre to the input's aspect instead of stretching the whole image (the default:
    /// it measured R@1 97.3 against 94.5 stretched; see docs/RESULTS.md). `--center-crop false` stretches.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub center_crop: bool,
}

/// A transformer readout: `Some(k)` after block k, `None` after the final layer.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Readout(pub Option<usize>);

/// `--block K` or `--block final`; `0` stays as the old spelling of `final`.
pub fn parse_readout(value: &str) -> Result<Readout, String> {
    match value {
        "final" | "0" => Ok(Readout(None)),
        k => k.parse().map(|k| Readout(Some(k))).map_err(|_| format!("expected a block number or `final`, got {k:?}")),
    }
}

impl EncoderArgs {
    pub fn config(&self) -> anyhow::Result<EncoderConfig> {
        let (mut config, vlad_k) = self.resolve_readout()?;
        let trained = self.head.install()?;
        let netvlad = matches!(trained, Some(Trained::NetVlad { .. }));
        if netvlad && (self.aggregator.is_some() || self.vocab.is_some()) {
            bail!("a NetVLAD checkpoint is the aggregator: leave --aggregator and --vocab out");
        }
        config.aggregator = match (vlad_k, &self.aggregator) {
            // The checkpoint replaces VLAD, so no vocabulary is looked up for the readout.
            (Some(_), _) if netvlad => config.aggregator,
            (Some(k), _) => {
                let vocab = vlad::choose(&config.readout(), k, self.vocab.as_deref())?;
                Aggregator::Vlad { k, vocab: vocab.hash }
            }
            (None, Some(name)) => Aggregator::parse(name)?,
            (None, None) => config.aggregator,
        };
        if self.vocab.is_some() && !matches!(config.aggregator, Aggregator::Vlad { .. }) {
            bail!("--vocab needs --aggregator vlad");
        }
        if let Some(path) = &self.whiten {
            config.whiten = Some(Whitening::install(ProjectionKind::Pca, path)?.reference(ProjectionKind::Pca));
        }
        if let Some(trained) = trained {
            // A GeM exponent takes the readout the other flags give (`--aggregator gem` reads block 8).
            trained.apply(&mut config)?;
        }
        self.apply_preprocess(&mut config)?;
        config.validate()?;
        Ok(config)
    }

    /// The encoder that `vocab fit` samples patch features from: the model, block and facet
    /// resolved as [`Self::config`] resolves them for VLAD, but no vocabulary looked up (the fit
    /// makes one, so for a readout that ships none there is nothing to find yet).
    pub fn patch_feature_config(&self) -> anyhow::Result<EncoderConfig> {
        if self.aggregator.is_some() || self.vocab.is_some() || self.whiten.is_some() || self.head.head.is_some() {
            bail!(
                "vocab fit reads the backbone's patch features: leave out --aggregator, --vocab, --whiten and --head"
            );
        }
        let (mut config, _) = self.resolve_readout()?;
        config.aggregator = Aggregator::Mean;
        self.apply_preprocess(&mut config)?;
        config.validate()?;
        Ok(config)
    }

    /// The model, block and facet, with the VLAD size when VLAD is the aggregator (`vlad` /
    /// `vlad32` / no --aggregator on DINOv2; `vlad32-1a2b3c4d` names its vocabulary by hash and is
    /// parsed as any other aggregator).
    fn resolve_readout(&self) -> anyhow::Result<(EncoderConfig, Option<usize>)> {
        let model = match &self.model {
            Some(name) => ModelKind::from_name(name)?,
            None => EncoderConfig::DEFAULT_MODEL,
        };
        let mut config = EncoderConfig::default_for(model);
        let vlad_k = match &self.aggregator {
            Some(name) => name.strip_prefix("vlad").filter(|rest| !rest.contains('-')).map(str::to_string),
            None => (model == ModelKind::Dinov2S14).then(String::new),
        };
        if vlad_k.is_some() && model == ModelKind::Dinov2S14 {
            config.block = Some(EncoderConfig::VLAD_BLOCK);
            config.facet = Facet::Value;
        }
        if let Some(Readout(block)) = self.block {
            config.block = block;
        }
        if let Some(facet) = &self.facet {
            config.facet = Facet::parse(facet)?;
        }
        let vlad_k = match vlad_k {
            Some(k) if k.is_empty() => Some(EncoderConfig::VLAD_K),
            Some(k) => Some(k.parse().context("--aggregator vladK")?),
            None => None,
        };
        Ok((config, vlad_k))
    }

    fn apply_preprocess(&self, config: &mut EncoderConfig) -> anyhow::Result<()> {
        let (w, h) = self.size.split_once('x').context("--size must look like 224x224")?;
        config.preprocess.width = w.parse().context("--size width")?;
        config.preprocess.height = h.parse().context("--size height")?;
        config.preprocess.center_crop = self.center_crop;
        Ok(())
    }
}

/// `--head FILE`: what `panoloc train` wrote (its `best.safetensors`): a linear head applied after
/// the aggregator in place of a whitening, a NetVLAD layer in place of VLAD, or a GeM exponent. A
/// head or a layer is copied into $PANOLOC_HOME/tables and named by hash in the encoder id
/// (`+head512-1a2b3c4d`, `netvlad32-1a2b3c4d`), an exponent by its value (`gem2.81`), so galleries
/// and queries of two checkpoints never meet.
#[derive(Args, Clone, Default)]
pub struct HeadArg {
    /// A checkpoint trained by `panoloc train` (its best.safetensors: a head, a NetVLAD layer or a GeM
    /// exponent), named in the encoder id
    #[arg(long)]
    pub head: Option<PathBuf>,
}

impl HeadArg {
    /// Installs the checkpoint, if one was given, and returns how an encoder id names it.
    pub fn install(&self) -> anyhow::Result<Option<Trained>> {
        self.head.as_deref().map(Trained::install).transpose()
    }

    /// For commands that take their encoder from a gallery: installs the checkpoint (so its hash
    /// resolves here) and refuses a gallery built without it or with another.
    pub fn check_gallery(&self, gallery_encoder: &EncoderId) -> anyhow::Result<()> {
        if let Some(trained) = self.install()? {
            trained.ensure_in(&EncoderConfig::from_id(gallery_encoder)?)?;
        }
        Ok(())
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
    let config = args.encoder.config()?;
    let encoder = Encoder::load(config, weights::var_builder(config.model, &Device::Cpu)?)?;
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

#[cfg(test)]
mod tests {
    use clap::Parser;
    use panoloc::encoder::{Aggregator, EncoderConfig};

    use super::EncoderArgs;

    #[derive(Parser)]
    struct Flags {
        #[command(flatten)]
        encoder: EncoderArgs,
    }

    fn config(argv: &[&str]) -> EncoderConfig {
        Flags::try_parse_from(std::iter::once("panoloc").chain(argv.iter().copied())).unwrap().encoder.config().unwrap()
    }

    #[test]
    fn no_flags_mean_the_product_default() {
        assert_eq!(config(&[]), EncoderConfig::product_default());
        assert_eq!(config(&["--model", "dinov2-s14"]), EncoderConfig::product_default());
        assert_eq!(config(&["--aggregator", "vlad"]), EncoderConfig::product_default());
    }

    #[test]
    fn other_aggregators_keep_their_own_block_and_facet() {
        assert_eq!(
            config(&["--model", "dinov2-s14", "--aggregator", "cls+gem"]).id().0,
            "dinov2-s14.b8/cls+gem/224x224+crop/bilinear"
        );
        assert_eq!(config(&["--model", "mobilenetv2"]).id().0, "mobilenetv2/mean/224x224+crop/bilinear");
        // VLAD reads the value facet unless told otherwise, at the block asked for.
        assert_eq!(
            config(&["--block", "8", "--aggregator", "vlad"]).id().0,
            "dinov2-s14.b8v/vlad32-4a1a9a15/224x224+crop/bilinear"
        );
    }

    #[test]
    fn vocab_fit_reads_the_vlad_readout_of_any_block_without_a_vocabulary() {
        let flags =
            |argv: &[&str]| Flags::try_parse_from(std::iter::once("panoloc").chain(argv.iter().copied())).unwrap();
        // Block 6 ships no vocabulary: `config` must refuse it, the fit must not need one.
        assert!(flags(&["--block", "6"]).encoder.config().is_err());
        let fit = flags(&["--model", "dinov2-s14", "--block", "6"]).encoder.patch_feature_config().unwrap();
        assert_eq!(fit.readout(), "dinov2-s14.b6v");
        assert_eq!(fit.aggregator, Aggregator::Mean);
        assert_eq!(flags(&[]).encoder.patch_feature_config().unwrap().readout(), "dinov2-s14.b7v");
        let token = flags(&["--block", "8", "--facet", "token"]).encoder.patch_feature_config().unwrap();
        assert_eq!(token.readout(), "dinov2-s14.b8");
        for explicit in [&["--aggregator", "vlad"][..], &["--aggregator", "gem"], &["--whiten", "w.safetensors"]] {
            assert!(flags(explicit).encoder.patch_feature_config().is_err(), "{explicit:?}");
        }
    }

    #[test]
    fn block_final_reads_after_the_last_layer() {
        let final_cls = config(&["--model", "dinov2-s14", "--block", "final", "--aggregator", "cls"]);
        assert_eq!(final_cls.block, None);
        assert_eq!(final_cls.id().0, "dinov2-s14/cls/224x224+crop/bilinear");
        assert_eq!(
            config(&["--model", "dinov2-s14", "--block", "0", "--aggregator", "cls"]),
            final_cls,
            "the old spelling"
        );
        assert!(Flags::try_parse_from(["panoloc", "--block", "last"]).is_err());
    }
}
