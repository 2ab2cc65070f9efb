//! What `panoloc train` writes, as `--head FILE` names it: a linear head after the aggregator
//! (`+head512-1a2b3c4d`), a NetVLAD layer in place of VLAD (`netvlad32-1a2b3c4d`), a GeM
//! exponent (`gem2.81`) or fine-tuned DINOv2 blocks (`dinov2-s14.b7v+last2-1a2b3c4d`). The file
//! says which by its tensors. A head, a layer or blocks are copied into the tables directory and
//! named in the encoder id by hash; an exponent is named by its value. So a gallery built with one
//! checkpoint refuses queries encoded with another.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{Context, bail};
use safetensors::{Dtype, SafeTensors, tensor::TensorView};

use super::netvlad::NetVlad;
use super::tuned::{TunedBlocks, TunedRef};
use super::vlad::{VocabularyInfo, read_f32, read_info};
use super::whiten::Whitening;
use super::{Aggregator, EncoderConfig, ProjectionKind, WhitenRef};

/// A trained checkpoint, as an encoder configuration names it.
#[derive(Debug, Clone, PartialEq)]
pub enum Trained {
    Head(WhitenRef),
    NetVlad {
        k: usize,
        layer: super::vlad::TableHash,
    },
    /// A GeM exponent and the readout it was trained to pool.
    Gem {
        p: f32,
        readout: String,
    },
    /// Fine-tuned last blocks of the readout they were trained from.
    Blocks {
        tuned: TunedRef,
        readout: String,
    },
}

/// A trained GeM exponent's file: `gem_p` [1] and the readout it pools.
#[derive(Debug, Clone, PartialEq)]
pub struct GemExponent {
    pub p: f32,
    pub info: VocabularyInfo,
}

impl GemExponent {
    const TENSOR: &str = "gem_p";

    pub fn to_bytes(&self) -> anyhow::Result<Vec<u8>> {
        if !(self.p.is_finite() && self.p > 0.0) {
            bail!("a GeM exponent must be positive, got {}", self.p);
        }
        let bytes = self.p.to_le_bytes();
        let metadata = HashMap::from([("panoloc".to_string(), serde_json::to_string(&self.info)?)]);
        let view = TensorView::new(Dtype::F32, vec![1], &bytes)?;
        Ok(safetensors::serialize([(Self::TENSOR, view)], Some(metadata))?)
    }

    pub fn from_bytes(bytes: &[u8]) -> anyhow::Result<Self> {
        let (values, _) = read_f32(bytes, Self::TENSOR)?;
        let [p] = values[..] else { bail!("{} must hold one value", Self::TENSOR) };
        let info = serde_json::from_str(&read_info(bytes)?).context("GeM metadata")?;
        Ok(Self { p, info })
    }

    fn is_gem_file(bytes: &[u8]) -> bool {
        SafeTensors::deserialize(bytes).is_ok_and(|t| t.tensor(Self::TENSOR).is_ok())
    }
}

impl Trained {
    /// Installs the checkpoint at `path` into the tables directory and says how ids name it.
    pub fn install(path: &Path) -> anyhow::Result<Self> {
        let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        if GemExponent::is_gem_file(&bytes) {
            let gem = GemExponent::from_bytes(&bytes).with_context(|| format!("reading {}", path.display()))?;
            return Ok(Self::Gem { p: gem.p, readout: gem.info.readout });
        }
        if TunedBlocks::is_blocks_file(&bytes) {
            let blocks = TunedBlocks::install_bytes(&bytes).with_context(|| format!("reading {}", path.display()))?;
            return Ok(Self::Blocks { tuned: blocks.reference(), readout: blocks.info.readout });
        }
        if NetVlad::is_netvlad_file(&bytes) {
            let layer = NetVlad::install_bytes(&bytes).with_context(|| format!("reading {}", path.display()))?;
            return Ok(Self::NetVlad { k: layer.k, layer: layer.hash });
        }
        let head = Whitening::install_bytes(ProjectionKind::Head, &bytes)
            .with_context(|| format!("reading {} (neither a head nor a NetVLAD layer)", path.display()))?;
        Ok(Self::Head(head.reference(ProjectionKind::Head)))
    }

    /// Puts the checkpoint into `config`: the head after the aggregator, the layer or the
    /// exponent as the aggregator, or the blocks into the backbone. A layer's readout is checked
    /// when the encoder loads it; an exponent's and the blocks' here, so a mismatch is named before
    /// any weights load.
    pub fn apply(&self, config: &mut EncoderConfig) -> anyhow::Result<()> {
        match self {
            Self::Head(head) => config.whiten = Some(*head),
            Self::NetVlad { k, layer } => config.aggregator = Aggregator::NetVlad { k: *k, layer: *layer },
            Self::Gem { p, readout } => {
                if *readout != config.readout() {
                    bail!("the GeM exponent was trained on {readout}; the encoder flags read {}", config.readout());
                }
                config.aggregator = Aggregator::Gem { p: *p };
            }
            Self::Blocks { tuned, readout } => {
                if *readout != config.readout() {
                    bail!(
                        "the fine-tuned blocks were trained on {readout}; the encoder flags read {}",
                        config.readout()
                    );
                }
                config.tuned = Some(*tuned);
            }
        }
        Ok(())
    }

    /// Refuses `config` (a gallery's) unless it names this checkpoint.
    pub fn ensure_in(&self, config: &EncoderConfig) -> anyhow::Result<()> {
        let (named, ok) = match self {
            Self::Head(head) => {
                (format!("+{}{}-{}", head.kind.name(), head.dims, head.hash), config.whiten == Some(*head))
            }
            Self::NetVlad { k, layer } => {
                let aggregator = Aggregator::NetVlad { k: *k, layer: *layer };
                (aggregator.id(), config.aggregator == aggregator)
            }
            Self::Gem { p, readout } => {
                let aggregator = Aggregator::Gem { p: *p };
                (
                    format!("{readout}/{}", aggregator.id()),
                    config.aggregator == aggregator && *readout == config.readout(),
                )
            }
            Self::Blocks { tuned, readout } => {
                (format!("{readout}{}", tuned.suffix()), config.tuned == Some(*tuned) && *readout == config.readout())
            }
        };
        if !ok {
            bail!("the gallery's encoder is {}, which does not name the trained {named}", config.id());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::weights::ModelKind;

    #[test]
    fn a_gem_exponent_names_its_value_and_refuses_another_readout() {
        let info = VocabularyInfo { readout: "mobilenetv2".into(), fitted_with: "test".into() };
        let gem = GemExponent { p: 2.81, info };
        let bytes = gem.to_bytes().unwrap();
        assert!(GemExponent::is_gem_file(&bytes) && !NetVlad::is_netvlad_file(&bytes));
        assert_eq!(GemExponent::from_bytes(&bytes).unwrap(), gem);
        assert!(GemExponent { p: -1.0, ..gem.clone() }.to_bytes().is_err());
        let trained = Trained::Gem { p: gem.p, readout: "mobilenetv2".into() };
        let mut config = EncoderConfig::default_for(ModelKind::MobileNetV2);
        trained.apply(&mut config).unwrap();
        assert_eq!(config.aggregator, Aggregator::Gem { p: 2.81 });
        assert_eq!(EncoderConfig::from_id(&config.id()).unwrap(), config, "the id carries the exponent");
        assert!(trained.ensure_in(&config).is_ok());
        assert!(trained.ensure_in(&EncoderConfig::default_for(ModelKind::MobileNetV2)).is_err());
        let mut dinov2 = EncoderConfig::default_for(ModelKind::Dinov2S14);
        assert!(trained.apply(&mut dinov2).is_err(), "trained on another readout");
    }
}
