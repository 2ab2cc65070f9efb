//! Encoders: preprocessing, a backbone network and an aggregator, from an image to a descriptor.
//!
//! Queries and panorama windows go through the same [`Encoder`], so their descriptors live in one
//! space. Every descriptor carries an [`EncoderId`] naming the model, readout, aggregator and
//! input size; descriptors of different ids are never compared.

pub mod aggregate;
mod dense;
pub mod dinov2;
pub mod efficientnet_lite0;
pub mod mobilenetv2;
pub mod netvlad;
pub mod ops;
pub mod preprocess;
mod shared_map;
pub mod tables;
pub mod trained;
pub mod tuned;
pub mod vlad;
pub mod whiten;

use std::sync::Arc;

use anyhow::{Context, bail};
use candle_core::{Device, Tensor};
use candle_nn::VarBuilder;
use image::RgbImage;
use serde::{Deserialize, Serialize};

pub use aggregate::Aggregator;
pub use preprocess::{Preprocess, ResizeFilter};

use crate::weights::ModelKind;

/// What a backbone hands to the aggregator.
#[derive(Debug, Clone)]
pub enum Features {
    /// Transformer tokens: `cls` is [B, D], `patches` is [B, rows*cols, D] in row-major order.
    Tokens { cls: Tensor, patches: Tensor, grid: (usize, usize) },
    /// A CNN feature map [B, C, H, W].
    Map(Tensor),
}

impl Features {
    /// The features per position, [B, positions, channels]: a transformer's patch tokens, or a CNN
    /// map's columns in row-major order. What GeM, VLAD and NetVLAD pool over.
    pub fn per_position(&self) -> candle_core::Result<Tensor> {
        match self {
            Self::Tokens { patches, .. } => Ok(patches.clone()),
            Self::Map(map) => map.flatten_from(2)?.transpose(1, 2)?.contiguous(),
        }
    }
}

/// A network that maps an ImageNet-normalised RGB batch [B, 3, H, W] to features.
pub trait Backbone: Send + Sync {
    fn forward_features(&self, images: &Tensor) -> candle_core::Result<Features>;

    /// A transformer's residual stream entering `block` (1-based), [B, tokens, D], class token
    /// first: where fine-tuning the last blocks starts. CNNs have none.
    fn hidden_entering(&self, _images: &Tensor, block: usize) -> candle_core::Result<Tensor> {
        candle_core::bail!("only a transformer has a residual stream to read before block {block}")
    }
}

/// Which features of a transformer block are read out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Facet {
    /// The block's output tokens, after the final LayerNorm (`--block K` reads block K's output).
    #[default]
    Token,
    /// The attention's value projection of block K's input after its norm1 (AnyLoc's `value`
    /// facet of layer K-1, 0-based); written `.bKv` in the encoder id.
    Value,
}

impl Facet {
    pub fn parse(name: &str) -> anyhow::Result<Self> {
        match name {
            "token" | "tokens" => Ok(Self::Token),
            "value" => Ok(Self::Value),
            other => bail!("unknown facet {other:?}; use token or value"),
        }
    }
}

/// What produced the linear table after the aggregator. Both are the same kind of table (a mean and
/// a [d, D] projection, then L2), applied by one code path; the kind only says where it came from,
/// so a trained head never passes for a fitted whitening in an id or in the tables directory.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ProjectionKind {
    /// PCA-whitening fitted by `panoloc vocab whiten`: `+pcaD-hash` in the id, `pca-hash` on disk.
    #[default]
    Pca,
    /// A linear head trained by `panoloc train`: `+headD-hash` in the id, `head-hash` on disk.
    Head,
}

impl ProjectionKind {
    /// The id's and the tables directory's name for this kind.
    pub fn name(self) -> &'static str {
        match self {
            Self::Pca => "pca",
            Self::Head => "head",
        }
    }
}

/// An optional linear table after the aggregator: `dims` outputs, the pinned table of `hash`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WhitenRef {
    pub kind: ProjectionKind,
    pub dims: usize,
    pub hash: vlad::TableHash,
}

/// Everything that decides what a descriptor means.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EncoderConfig {
    pub model: ModelKind,
    /// For transformers: read tokens after this block (1-based) instead of the final layer.
    pub block: Option<usize>,
    /// For transformers: which features of `block` are read.
    pub facet: Facet,
    /// Fine-tuned weights for the last blocks of the readout (`+lastK-hash` after it in the id).
    pub tuned: Option<tuned::TunedRef>,
    pub aggregator: Aggregator,
    /// PCA-whitening after the aggregator (then L2), named `+pcaD-hash` after it in the id.
    pub whiten: Option<WhitenRef>,
    pub preprocess: Preprocess,
}

impl EncoderConfig {
    /// The measured best configuration per model (see `../shared/models.md`): GAP for the CNNs,
    /// GeM over block 8's tokens for DINOv2, whose last blocks were fine-tuned away from retrieval.
    pub fn default_for(model: ModelKind) -> Self {
        let (block, aggregator) = match model {
            ModelKind::Dinov2S14 => (Some(8), Aggregator::Gem { p: Aggregator::DEFAULT_GEM_P }),
            ModelKind::MobileNetV2 | ModelKind::EfficientNetLite0 => (None, Aggregator::Mean),
        };
        let preprocess = Preprocess { width: 224, height: 224, filter: ResizeFilter::Bilinear, center_crop: false };
        Self { model, block, facet: Facet::Token, tuned: None, aggregator, whiten: None, preprocess }
    }

    /// What `index`, `localize`, `serve` and `demo` use when no encoder flag is given: VLAD over
    /// the shipped 32-word vocabulary of DINOv2 block 7's value facet, centre-cropped. It had the
    /// best R@1 on the `hard` and `neighbour` protocols of the training split at the same
    /// `synthetic` R@1 (docs/RESULTS.md, "The default (issue 13)", with its even-split figures).
    pub fn product_default() -> Self {
        let mut config = Self::default_for(ModelKind::Dinov2S14);
        config.block = Some(Self::VLAD_BLOCK);
        config.facet = Facet::Value;
        let vocab = vlad::Vocabulary::builtin_for(&config.readout(), Self::VLAD_K)
            .expect("a vocabulary ships for the default readout (encoder/vocab/)");
        config.aggregator = Aggregator::Vlad { k: Self::VLAD_K, vocab: vocab.hash };
        config.preprocess.center_crop = true;
        config
    }

    /// The model the product default runs.
    pub const DEFAULT_MODEL: ModelKind = ModelKind::Dinov2S14;
    /// VLAD's defaults on DINOv2: block 7 (1-based) and 32 centres, as measured.
    pub const VLAD_BLOCK: usize = 7;
    pub const VLAD_K: usize = 32;

    /// Checks the combination before any weights are loaded.
    pub fn validate(&self) -> anyhow::Result<()> {
        let Preprocess { width, height, .. } = self.preprocess;
        match self.model {
            ModelKind::Dinov2S14 => {
                if width % 14 != 0 || height % 14 != 0 {
                    bail!("{} needs an input size that is a multiple of 14, got {width}x{height}", self.model);
                }
                if let Some(k) = self.block.filter(|k| !(1..=12).contains(k)) {
                    bail!("{} has blocks 1..=12, got {k}", self.model);
                }
                if self.facet == Facet::Value && self.block.is_none() {
                    bail!("the value facet needs a block (--block 1..=12)");
                }
                if let Some(tuned) = self.tuned {
                    let readout = self.block.unwrap_or(dinov2::DEPTH);
                    if tuned.blocks == 0 || tuned.blocks > readout {
                        bail!("{} reads block {readout}: it cannot fine-tune its last {}", self.model, tuned.blocks);
                    }
                    if tuned.embedding && tuned.blocks != readout {
                        bail!(
                            "a fine-tuned embedding comes with every block the readout runs ({readout}), not {}",
                            tuned.blocks
                        );
                    }
                }
            }
            ModelKind::MobileNetV2 | ModelKind::EfficientNetLite0 => {
                if self.block.is_some() {
                    bail!("--block applies to transformers only, not {}", self.model);
                }
                if self.aggregator.needs_cls() {
                    bail!("aggregator {} needs a class token; {} has none", self.aggregator.id(), self.model);
                }
                if self.facet != Facet::Token {
                    bail!("--facet applies to transformers only, not {}", self.model);
                }
                if self.tuned.is_some() {
                    bail!("fine-tuned blocks apply to transformers only, not {}", self.model);
                }
                if self.aggregator.is_vlad() {
                    bail!("{} runs on transformer patch features, not on {}", self.aggregator.id(), self.model);
                }
                if width < 32 || height < 32 {
                    bail!("{} needs an input of at least 32x32, got {width}x{height}", self.model);
                }
            }
        }
        Ok(())
    }

    /// The id every descriptor made with this configuration carries.
    pub fn id(&self) -> EncoderId {
        let p = &self.preprocess;
        let crop = if p.center_crop { "+crop" } else { "" };
        let whiten = self.whiten.map(|w| format!("+{}{}-{}", w.kind.name(), w.dims, w.hash)).unwrap_or_default();
        let tuned = self.tuned.map(|t| t.suffix()).unwrap_or_default();
        EncoderId(format!(
            "{}{tuned}/{}{whiten}/{}x{}{crop}/{}",
            self.readout(),
            self.aggregator.id(),
            p.width,
            p.height,
            p.filter.name()
        ))
    }

    /// The model and, for transformers, the block and facet, e.g. `dinov2-s14.b8v` (block 8's
    /// value facet): the id's first part, less any fine-tuned blocks. A vocabulary records the
    /// readout it was fitted on, and fine-tuned blocks the readout they start from.
    pub fn readout(&self) -> String {
        let facet = match self.facet {
            Facet::Token => "",
            Facet::Value => "v",
        };
        let block = self.block.map(|k| format!(".b{k}{facet}")).unwrap_or_default();
        format!("{}{block}", self.model)
    }

    /// Parses what [`EncoderConfig::id`] writes, so a gallery can rebuild the encoder it was made with.
    pub fn from_id(id: &EncoderId) -> anyhow::Result<Self> {
        let text = id.0.as_str();
        let parts: Vec<&str> = text.split('/').collect();
        let [model_block, aggregator, size, filter] = parts[..] else {
            bail!("encoder id {text:?} is not model[.bK[v]][+lastK-hash|+allK-hash]/aggregator/WxH[+crop]/filter");
        };
        let (model_block, tuned) = match model_block.split_once('+') {
            Some((model_block, tuned)) => (model_block, Some(tuned::TunedRef::parse(tuned)?)),
            None => (model_block, None),
        };
        let (model, block, facet) = match model_block.split_once(".b") {
            Some((model, block)) => {
                let (block, facet) = match block.strip_suffix('v') {
                    Some(block) => (block, Facet::Value),
                    None => (block, Facet::Token),
                };
                (model, Some(block.parse().with_context(|| format!("block in {text:?}"))?), facet)
            }
            None => (model_block, None, Facet::Token),
        };
        let projection = [ProjectionKind::Pca, ProjectionKind::Head]
            .into_iter()
            .find_map(|kind| aggregator.rsplit_once(&format!("+{}", kind.name())).map(|(a, rest)| (kind, a, rest)));
        let (aggregator, whiten) = match projection {
            Some((kind, aggregator, table)) => {
                let (dims, hash) =
                    table.split_once('-').with_context(|| format!("{} table in {text:?}", kind.name()))?;
                let dims = dims.parse().with_context(|| format!("{} dimensions in {text:?}", kind.name()))?;
                (aggregator, Some(WhitenRef { kind, dims, hash: vlad::TableHash::parse(hash)? }))
            }
            None => (aggregator, None),
        };
        let (size, center_crop) = match size.strip_suffix("+crop") {
            Some(size) => (size, true),
            None => (size, false),
        };
        let (width, height) = size.split_once('x').with_context(|| format!("size in {text:?}"))?;
        let filter = [ResizeFilter::Bilinear, ResizeFilter::Bicubic, ResizeFilter::Lanczos3]
            .into_iter()
            .find(|f| f.name() == filter)
            .with_context(|| format!("unknown resize filter {filter:?} in {text:?}"))?;
        let preprocess = Preprocess {
            width: width.parse().with_context(|| format!("width in {text:?}"))?,
            height: height.parse().with_context(|| format!("height in {text:?}"))?,
            filter,
            center_crop,
        };
        let config = Self {
            model: ModelKind::from_name(model)?,
            block,
            facet,
            tuned,
            aggregator: Aggregator::parse(aggregator)?,
            whiten,
            preprocess,
        };
        config.validate()?;
        if &config.id() != id {
            bail!("encoder id {text:?} is not in canonical form (expected {})", config.id());
        }
        Ok(config)
    }

    /// The backbone's features per image as [`Features::per_position`] lays them out:
    /// (positions, channels).
    pub fn position_shape(&self) -> (usize, usize) {
        let (width, height) = (self.preprocess.width as usize, self.preprocess.height as usize);
        match self.model {
            ModelKind::Dinov2S14 => {
                let side = dinov2::PATCH_SIZE;
                ((width / side) * (height / side), 384)
            }
            // Five stride-2 stages, each rounding up.
            ModelKind::MobileNetV2 | ModelKind::EfficientNetLite0 => (width.div_ceil(32) * height.div_ceil(32), 1280),
        }
    }

    /// The descriptor length.
    pub fn dim(&self) -> usize {
        let channels = match self.model {
            ModelKind::Dinov2S14 => 384,
            ModelKind::MobileNetV2 | ModelKind::EfficientNetLite0 => 1280,
        };
        match self.whiten {
            Some(w) => w.dims,
            None => self.aggregator.dim(channels),
        }
    }

    /// This configuration without its whitening: what a whitening table is fitted on.
    pub fn unwhitened(&self) -> Self {
        Self { whiten: None, ..*self }
    }
}

/// Names what produced a descriptor, e.g. `mobilenetv2/mean/224x224/bilinear`.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct EncoderId(pub String);

impl EncoderId {
    /// Refuses to compare descriptors that were made differently.
    pub fn ensure_same(&self, other: &EncoderId) -> anyhow::Result<()> {
        if self != other {
            bail!("descriptor from encoder {other} cannot be compared with encoder {self}");
        }
        Ok(())
    }
}

impl std::fmt::Display for EncoderId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

/// A loaded encoder: preprocessing, backbone and aggregator.
pub struct Encoder {
    config: EncoderConfig,
    id: EncoderId,
    backbone: Box<dyn Backbone>,
    /// VLAD's centres, when the aggregator is VLAD.
    vocabulary: Option<Arc<vlad::Vocabulary>>,
    /// The trained layer, when the aggregator is NetVLAD.
    netvlad: Option<Arc<netvlad::NetVlad>>,
    whitening: Option<Arc<whiten::Whitening>>,
    device: Device,
}

impl Encoder {
    /// Builds `config`'s encoder over the weights it is given, read by tensor name as
    /// candle-transformers models read theirs; `weights::var_builder` gives the pinned ones. It
    /// computes on the `VarBuilder`'s device. The fitted tables the config names (a vocabulary, a
    /// whitening, a head) are read from the table store.
    pub fn load(config: EncoderConfig, weights: VarBuilder) -> anyhow::Result<Self> {
        config.validate()?;
        let vocabulary = match config.aggregator {
            Aggregator::Vlad { k, vocab } => {
                let vocabulary = vlad::Vocabulary::resolve(vocab)?;
                if vocabulary.k != k || vocabulary.info.readout != config.readout() {
                    bail!(
                        "vocabulary {vocab} has {} centres fitted on {}, not {k} on {}",
                        vocabulary.k,
                        vocabulary.info.readout,
                        config.readout()
                    );
                }
                Some(vocabulary)
            }
            _ => None,
        };
        let netvlad = match config.aggregator {
            Aggregator::NetVlad { k, layer } => {
                let table = netvlad::NetVlad::resolve(layer)?;
                if table.k != k || table.info.readout != config.readout() {
                    bail!(
                        "NetVLAD layer {layer} has {} centres on {}, not {k} on {}",
                        table.k,
                        table.info.readout,
                        config.readout()
                    );
                }
                Some(table)
            }
            _ => None,
        };
        let whitening = match config.whiten {
            Some(WhitenRef { kind, dims, hash }) => {
                let whitening = whiten::Whitening::resolve(kind, hash)?;
                let input = config.unwhitened().id();
                if whitening.out_dim != dims || whitening.info.input != input.0 {
                    bail!(
                        "{} table {hash} maps {} to {} dimensions, not {input} to {dims}",
                        kind.name(),
                        whitening.info.input,
                        whitening.out_dim
                    );
                }
                Some(whitening)
            }
            None => None,
        };
        let weights = match config.tuned {
            Some(reference) => {
                let blocks = tuned::TunedBlocks::resolve(reference.hash)?;
                if blocks.reference() != reference || blocks.info.readout != config.readout() {
                    bail!(
                        "fine-tuned blocks {} are {} of {}, not {} of {}",
                        reference.hash,
                        blocks.reference().suffix(),
                        blocks.info.readout,
                        reference.suffix(),
                        config.readout()
                    );
                }
                blocks.overlay(weights)?
            }
            None => weights,
        };
        let device = weights.device().clone();
        let backbone: Box<dyn Backbone> = match config.model {
            ModelKind::Dinov2S14 => Box::new(dinov2::Dinov2::load_facet(weights, config.block, config.facet)?),
            ModelKind::MobileNetV2 => Box::new(mobilenetv2::MobileNetV2::load(weights)?),
            ModelKind::EfficientNetLite0 => Box::new(efficientnet_lite0::EfficientNetLite0::load(weights)?),
        };
        Ok(Self { config, id: config.id(), backbone, vocabulary, netvlad, whitening, device })
    }

    pub fn config(&self) -> &EncoderConfig {
        &self.config
    }

    pub fn id(&self) -> &EncoderId {
        &self.id
    }

    pub fn dim(&self) -> usize {
        self.config.dim()
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Encodes images into one descriptor each, as a single batch.
    pub fn encode_images(&self, images: &[RgbImage]) -> anyhow::Result<Vec<Descriptor>> {
        if images.is_empty() {
            return Ok(Vec::new());
        }
        let batch = self.config.preprocess.batch(images, &self.device)?;
        let rows = self.encode_tensor(&batch)?.to_vec2::<f32>()?;
        Ok(rows.into_iter().map(|values| Descriptor { encoder: self.id.clone(), values }).collect())
    }

    /// Encodes images as [`Encoder::encode_images`] does, and also returns each image's patch
    /// features (what the aggregator read), for re-ranking by local matches; None for a CNN.
    pub fn encode_images_with_patches(
        &self,
        images: &[RgbImage],
    ) -> anyhow::Result<(Vec<Descriptor>, Option<PatchFeatures>)> {
        if images.is_empty() {
            return Ok((Vec::new(), None));
        }
        let batch = self.config.preprocess.batch(images, &self.device)?;
        let features = self.backbone.forward_features(&batch).context("backbone forward pass")?;
        let patches = match &features {
            Features::Tokens { patches, grid, .. } => {
                let (n, tokens, dim) = patches.dims3()?;
                let flat = dense::flat(patches)?;
                Some(PatchFeatures {
                    grid: *grid,
                    dim,
                    images: flat.chunks(tokens * dim).take(n).map(<[f32]>::to_vec).collect(),
                })
            }
            Features::Map(_) => None,
        };
        let rows = self.aggregate(&features, &batch)?.to_vec2::<f32>()?;
        let descriptors = rows.into_iter().map(|values| Descriptor { encoder: self.id.clone(), values }).collect();
        Ok((descriptors, patches))
    }

    /// Encodes an already preprocessed [B, 3, H, W] batch into [B, dim] L2-normalised rows.
    pub fn encode_tensor(&self, batch: &Tensor) -> anyhow::Result<Tensor> {
        let features = self.backbone.forward_features(batch).context("backbone forward pass")?;
        self.aggregate(&features, batch)
    }

    fn aggregate(&self, features: &Features, batch: &Tensor) -> anyhow::Result<Tensor> {
        let descriptors = match (&self.vocabulary, &self.netvlad, features) {
            (Some(vocabulary), _, Features::Tokens { patches, .. }) => {
                let (images, _, channels) = patches.dims3()?;
                if channels != vocabulary.dim {
                    bail!("vocabulary {} is {}-d, the features are {channels}-d", vocabulary.hash, vocabulary.dim);
                }
                let rows = vlad::vlad_batch(&dense::flat(patches)?, images, vocabulary);
                Tensor::from_vec(rows, (images, vocabulary.k * vocabulary.dim), batch.device())?
            }
            (_, Some(layer), Features::Tokens { patches, .. }) => {
                let (images, _, channels) = patches.dims3()?;
                if channels != layer.dim {
                    bail!("NetVLAD layer {} is {}-d, the features are {channels}-d", layer.hash, layer.dim);
                }
                let rows = layer.aggregate_batch(&dense::flat(patches)?, images);
                Tensor::from_vec(rows, (images, layer.k * layer.dim), batch.device())?
            }
            _ => self.config.aggregator.apply(features)?,
        };
        match &self.whitening {
            Some(whitening) => {
                let (images, dim) = descriptors.dims2()?;
                if dim != whitening.in_dim {
                    bail!("whitening {} takes {}-d descriptors, got {dim}", whitening.hash, whitening.in_dim);
                }
                let rows = whitening.apply(&dense::flat(&descriptors)?);
                Ok(Tensor::from_vec(rows, (images, whitening.out_dim), batch.device())?)
            }
            None => Ok(descriptors),
        }
    }

    /// Each image's backbone features per position, [positions * channels] (see
    /// [`Features::per_position`]), before any aggregator: what training caches for NetVLAD or GeM.
    pub fn position_features(&self, images: &[RgbImage]) -> anyhow::Result<Vec<Vec<f32>>> {
        if images.is_empty() {
            return Ok(Vec::new());
        }
        let batch = self.config.preprocess.batch(images, &self.device)?;
        per_image(&self.backbone.forward_features(&batch).context("backbone forward pass")?.per_position()?)
    }

    /// Each image's residual stream entering `block` (see [`Backbone::hidden_entering`]), as
    /// [tokens * channels]: what training caches to fine-tune the blocks from there on.
    pub fn hidden_entering(&self, images: &[RgbImage], block: usize) -> anyhow::Result<Vec<Vec<f32>>> {
        if images.is_empty() {
            return Ok(Vec::new());
        }
        per_image(&self.backbone.hidden_entering(&self.config.preprocess.batch(images, &self.device)?, block)?)
    }

    /// Each image as the backbone takes it, ImageNet-normalised [3 * H * W]: what training caches
    /// to fine-tune the whole backbone, its embedding included (`--trainable all`).
    pub fn pixels(&self, images: &[RgbImage]) -> anyhow::Result<Vec<Vec<f32>>> {
        per_image(&self.config.preprocess.batch(images, &self.device)?)
    }

    /// The backbone's raw features, for callers that pool regions themselves.
    pub fn features(&self, batch: &Tensor) -> anyhow::Result<Features> {
        Ok(self.backbone.forward_features(batch)?)
    }
}

/// A batch [B, ...] as one flat row per image.
fn per_image(batch: &Tensor) -> anyhow::Result<Vec<Vec<f32>>> {
    let images = batch.dim(0)?;
    if images == 0 {
        return Ok(Vec::new());
    }
    let flat = dense::flat(batch)?;
    Ok(flat.chunks_exact(flat.len() / images).map(<[f32]>::to_vec).collect())
}

/// Each image's patch features, row-major over the patch grid: `images[i]` is [rows*cols, dim].
#[derive(Debug, Clone)]
pub struct PatchFeatures {
    /// (rows, cols) of patches.
    pub grid: (usize, usize),
    pub dim: usize,
    pub images: Vec<Vec<f32>>,
}

/// An L2-normalised global descriptor and the encoder that made it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Descriptor {
    pub encoder: EncoderId,
    pub values: Vec<f32>,
}

impl Descriptor {
    /// Cosine similarity (the dot product of unit vectors); refuses other encoders' descriptors.
    pub fn similarity(&self, other: &Descriptor) -> anyhow::Result<f32> {
        self.encoder.ensure_same(&other.encoder)?;
        Ok(self.values.iter().zip(&other.values).map(|(a, b)| a * b).sum())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_name_model_readout_aggregator_and_size() {
        assert_eq!(EncoderConfig::default_for(ModelKind::MobileNetV2).id().0, "mobilenetv2/mean/224x224/bilinear");
        assert_eq!(EncoderConfig::default_for(ModelKind::Dinov2S14).id().0, "dinov2-s14.b8/gem/224x224/bilinear");
    }

    #[test]
    fn load_reads_the_weights_it_is_given_and_nothing_else() {
        // No tensors given: the load fails on the first name the network asks for, rather than
        // fetching the pinned weights behind the caller's back.
        let empty = VarBuilder::from_tensors(std::collections::HashMap::new(), candle_core::DType::F32, &Device::Cpu);
        let err = Encoder::load(EncoderConfig::default_for(ModelKind::MobileNetV2), empty).err().expect("no weights");
        assert!(format!("{err:#}").contains("cannot find tensor"), "{err:#}");
        // Given weights of the right shapes (zeros here), it builds on their device.
        let zeros = VarBuilder::zeros(candle_core::DType::F32, &Device::Cpu);
        let encoder = Encoder::load(EncoderConfig::default_for(ModelKind::MobileNetV2), zeros).unwrap();
        assert!(encoder.device().is_cpu());
        assert_eq!(encoder.dim(), 1280);
    }

    #[test]
    fn the_product_default_is_vlad_over_block_7s_value_facet_with_the_shipped_vocabulary() {
        let config = EncoderConfig::product_default();
        assert_eq!(config.id().0, "dinov2-s14.b7v/vlad32-03e5c0b4/224x224+crop/bilinear");
        config.validate().unwrap();
        assert_eq!(EncoderConfig::from_id(&config.id()).unwrap(), config);
    }

    #[test]
    fn ids_parse_back_into_the_same_configuration() {
        let mut configs = vec![
            EncoderConfig::default_for(ModelKind::MobileNetV2),
            EncoderConfig::default_for(ModelKind::Dinov2S14),
            EncoderConfig::default_for(ModelKind::EfficientNetLite0),
        ];
        let mut c = EncoderConfig::default_for(ModelKind::Dinov2S14);
        c.aggregator = Aggregator::ClsGem { p: 2.5 };
        c.block = None;
        c.preprocess = Preprocess { width: 280, height: 210, filter: ResizeFilter::Bicubic, center_crop: true };
        configs.push(c);
        let mut v = EncoderConfig::default_for(ModelKind::Dinov2S14);
        v.facet = Facet::Value;
        v.block = Some(7);
        v.aggregator = Aggregator::Vlad { k: 32, vocab: vlad::TableHash(0x1a2b_3c4d) };
        assert_eq!(v.id().0, "dinov2-s14.b7v/vlad32-1a2b3c4d/224x224/bilinear");
        assert_eq!(v.dim(), 32 * 384);
        configs.push(v);
        let mut other = v;
        other.aggregator = Aggregator::Vlad { k: 32, vocab: vlad::TableHash(0x1a2b_3c4e) };
        assert_ne!(other.id(), v.id(), "another vocabulary, another id");
        configs.push(other);
        let mut w = v;
        w.whiten = Some(WhitenRef { kind: ProjectionKind::Pca, dims: 512, hash: vlad::TableHash(0xdead_beef) });
        assert_eq!(w.id().0, "dinov2-s14.b7v/vlad32-1a2b3c4d+pca512-deadbeef/224x224/bilinear");
        assert_eq!((w.dim(), w.unwhitened()), (512, v));
        configs.push(w);
        let mut h = v;
        h.whiten = Some(WhitenRef { kind: ProjectionKind::Head, dims: 512, hash: vlad::TableHash(0xdead_beef) });
        assert_eq!(h.id().0, "dinov2-s14.b7v/vlad32-1a2b3c4d+head512-deadbeef/224x224/bilinear");
        assert_ne!(h.id(), w.id(), "a trained head is not the whitening it started from");
        let trained = trained::Trained::Head(h.whiten.unwrap());
        assert!(trained.ensure_in(&h).is_ok() && trained.ensure_in(&w).is_err());
        let mut n = v;
        n.aggregator = Aggregator::NetVlad { k: 32, layer: vlad::TableHash(0xfeed_f00d) };
        assert_eq!(n.id().0, "dinov2-s14.b7v/netvlad32-feedf00d/224x224/bilinear");
        assert_eq!(n.dim(), 32 * 384);
        let layer = trained::Trained::NetVlad { k: 32, layer: vlad::TableHash(0xfeed_f00d) };
        assert!(layer.ensure_in(&n).is_ok() && layer.ensure_in(&v).is_err() && trained.ensure_in(&n).is_err());
        configs.push(n);
        configs.push(h);
        let mut t = v;
        t.tuned = Some(tuned::TunedRef { blocks: 2, embedding: false, hash: vlad::TableHash(0xabcd_ef01) });
        assert_eq!(t.id().0, "dinov2-s14.b7v+last2-abcdef01/vlad32-1a2b3c4d/224x224/bilinear");
        assert_eq!(t.readout(), "dinov2-s14.b7v", "the vocabulary's readout stays the untrained one");
        let blocks = trained::Trained::Blocks { tuned: t.tuned.unwrap(), readout: t.readout() };
        assert!(blocks.ensure_in(&t).is_ok() && blocks.ensure_in(&v).is_err());
        let mut applied = v;
        blocks.apply(&mut applied).unwrap();
        assert_eq!(applied, t);
        let mut too_deep = t;
        too_deep.tuned = Some(tuned::TunedRef { blocks: 8, embedding: false, hash: vlad::TableHash(1) });
        assert!(too_deep.validate().is_err(), "block 7 has no last 8 blocks");
        let mut whole = t;
        whole.tuned = Some(tuned::TunedRef { blocks: 7, embedding: true, hash: vlad::TableHash(2) });
        assert_eq!(whole.id().0, "dinov2-s14.b7v+all7-00000002/vlad32-1a2b3c4d/224x224/bilinear");
        let mut partial = whole;
        partial.tuned = Some(tuned::TunedRef { blocks: 6, embedding: true, hash: vlad::TableHash(2) });
        assert!(partial.validate().is_err(), "the embedding trains with every block the readout runs");
        configs.push(t);
        configs.push(whole);
        let mut g = EncoderConfig::default_for(ModelKind::Dinov2S14);
        g.aggregator = Aggregator::ClsGem { p: 3.0 };
        g.whiten = Some(WhitenRef { kind: ProjectionKind::Pca, dims: 256, hash: vlad::TableHash(7) });
        assert_eq!(g.id().0, "dinov2-s14.b8/cls+gem+pca256-00000007/224x224/bilinear");
        configs.push(g);
        for config in configs {
            assert_eq!(EncoderConfig::from_id(&config.id()).unwrap(), config, "{}", config.id());
        }
        for bad in [
            "mobilenetv2/mean/224x224",
            "resnet/mean/224x224/bilinear",
            "mobilenetv2/cls/224x224/bilinear",
            "dinov2-s14.b7v+first2-00000001/vlad32-1a2b3c4d/224x224/bilinear",
        ] {
            assert!(EncoderConfig::from_id(&EncoderId(bad.into())).is_err(), "{bad}");
        }
    }

    #[test]
    fn invalid_combinations_are_refused() {
        let mut c = EncoderConfig::default_for(ModelKind::MobileNetV2);
        c.aggregator = Aggregator::Cls;
        assert!(c.validate().is_err());
        let mut d = EncoderConfig::default_for(ModelKind::Dinov2S14);
        d.preprocess.width = 225;
        assert!(d.validate().is_err());
        d.preprocess.width = 224;
        d.block = Some(13);
        assert!(d.validate().is_err());
        d.block = None;
        d.facet = Facet::Value;
        assert!(d.validate().is_err(), "the value facet needs a block");
        let mut m = EncoderConfig::default_for(ModelKind::MobileNetV2);
        m.aggregator = Aggregator::Vlad { k: 32, vocab: vlad::TableHash(1) };
        assert!(m.validate().is_err());
    }

    #[test]
    fn descriptors_of_other_encoders_are_refused() {
        let a = Descriptor { encoder: EncoderId("a".into()), values: vec![1.0, 0.0] };
        let b = Descriptor { encoder: EncoderId("b".into()), values: vec![1.0, 0.0] };
        assert!(a.similarity(&b).is_err());
        assert_eq!(a.similarity(&a).unwrap(), 1.0);
    }
}
