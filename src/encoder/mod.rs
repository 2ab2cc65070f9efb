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
pub mod ops;
pub mod preprocess;
mod shared_map;
mod vector;

use anyhow::{Context, bail};
use candle_core::{Device, Tensor};
use image::RgbImage;
use serde::{Deserialize, Serialize};

pub use aggregate::Aggregator;
pub use preprocess::{Preprocess, ResizeFilter};

use crate::weights::{self, ModelKind};

/// What a backbone hands to the aggregator.
#[derive(Debug, Clone)]
pub enum Features {
    /// Transformer tokens: `cls` is [B, D], `patches` is [B, rows*cols, D] in row-major order.
    Tokens { cls: Tensor, patches: Tensor, grid: (usize, usize) },
    /// A CNN feature map [B, C, H, W].
    Map(Tensor),
}

/// A network that maps an ImageNet-normalised RGB batch [B, 3, H, W] to features.
pub trait Backbone: Send + Sync {
    fn forward_features(&self, images: &Tensor) -> candle_core::Result<Features>;
}

/// Everything that decides what a descriptor means.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EncoderConfig {
    pub model: ModelKind,
    /// For transformers: read tokens after this block (1-based) instead of the final layer.
    pub block: Option<usize>,
    pub aggregator: Aggregator,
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
        Self { model, block, aggregator, preprocess }
    }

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
            }
            ModelKind::MobileNetV2 | ModelKind::EfficientNetLite0 => {
                if self.block.is_some() {
                    bail!("--block applies to transformers only, not {}", self.model);
                }
                if self.aggregator.needs_cls() {
                    bail!("aggregator {} needs a class token; {} has none", self.aggregator.id(), self.model);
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
        let block = self.block.map(|k| format!(".b{k}")).unwrap_or_default();
        let p = &self.preprocess;
        let crop = if p.center_crop { "+crop" } else { "" };
        EncoderId(format!(
            "{}{block}/{}/{}x{}{crop}/{}",
            self.model,
            self.aggregator.id(),
            p.width,
            p.height,
            p.filter.name()
        ))
    }

    /// Parses what [`EncoderConfig::id`] writes, so a gallery can rebuild the encoder it was made with.
    pub fn from_id(id: &EncoderId) -> anyhow::Result<Self> {
        let text = id.0.as_str();
        let parts: Vec<&str> = text.split('/').collect();
        let [model_block, aggregator, size, filter] = parts[..] else {
            bail!("encoder id {text:?} is not model[.bK]/aggregator/WxH[+crop]/filter");
        };
        let (model, block) = match model_block.split_once(".b") {
            Some((model, block)) => (model, Some(block.parse().with_context(|| format!("block in {text:?}"))?)),
            None => (model_block, None),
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
        let config =
            Self { model: ModelKind::from_name(model)?, block, aggregator: Aggregator::parse(aggregator)?, preprocess };
        config.validate()?;
        if &config.id() != id {
            bail!("encoder id {text:?} is not in canonical form (expected {})", config.id());
        }
        Ok(config)
    }

    /// The descriptor length.
    pub fn dim(&self) -> usize {
        let channels = match self.model {
            ModelKind::Dinov2S14 => 384,
            ModelKind::MobileNetV2 | ModelKind::EfficientNetLite0 => 1280,
        };
        self.aggregator.dim(channels)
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
    device: Device,
}

impl Encoder {
    /// Loads `config`'s model from the weight cache, fetching it first if needed.
    pub fn load(config: EncoderConfig, device: &Device) -> anyhow::Result<Self> {
        config.validate()?;
        let vb = weights::var_builder(config.model, device)?;
        let backbone: Box<dyn Backbone> = match config.model {
            ModelKind::Dinov2S14 => Box::new(dinov2::Dinov2::load(vb, config.block)?),
            ModelKind::MobileNetV2 => Box::new(mobilenetv2::MobileNetV2::load(vb)?),
            ModelKind::EfficientNetLite0 => Box::new(efficientnet_lite0::EfficientNetLite0::load(vb)?),
        };
        Ok(Self { config, id: config.id(), backbone, device: device.clone() })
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

    /// Encodes an already preprocessed [B, 3, H, W] batch into [B, dim] L2-normalised rows.
    pub fn encode_tensor(&self, batch: &Tensor) -> anyhow::Result<Tensor> {
        let features = self.backbone.forward_features(batch).context("backbone forward pass")?;
        self.config.aggregator.apply(&features)
    }

    /// The backbone's raw features, for callers that pool regions themselves.
    pub fn features(&self, batch: &Tensor) -> anyhow::Result<Features> {
        Ok(self.backbone.forward_features(batch)?)
    }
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
        for config in configs {
            assert_eq!(EncoderConfig::from_id(&config.id()).unwrap(), config, "{}", config.id());
        }
        for bad in ["mobilenetv2/mean/224x224", "resnet/mean/224x224/bilinear", "mobilenetv2/cls/224x224/bilinear"] {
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
    }

    #[test]
    fn descriptors_of_other_encoders_are_refused() {
        let a = Descriptor { encoder: EncoderId("a".into()), values: vec![1.0, 0.0] };
        let b = Descriptor { encoder: EncoderId("b".into()), values: vec![1.0, 0.0] };
        assert!(a.similarity(&b).is_err());
        assert_eq!(a.similarity(&a).unwrap(), 1.0);
    }
}
