//! Fine-tuned DINOv2 blocks (`panoloc train --trainable last-k-blocks K`, or `all`): the trained
//! weights under the names the pinned checkpoint gives them (`encoder.layer.6.norm1.weight`...,
//! and for `all` the `embeddings.` tensors too), which override those tensors when the encoder
//! loads. The rest of the backbone stays pinned.
//!
//! A table file like the others: the tensors and a `panoloc` metadata entry naming the readout
//! they were trained for, pinned by hash. The encoder id writes it after the readout,
//! `dinov2-s14.b7v+last2-1a2b3c4d` (or `+all7-...` with the embedding); the tables directory holds
//! `blocks-1a2b3c4d.safetensors`.
//! The aggregator's vocabulary stays the one fitted on the untrained readout: training starts from
//! it and keeps it.

use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;

use anyhow::{Context, bail};
use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder};
use safetensors::{Dtype, SafeTensors, tensor::TensorView};
use serde::{Deserialize, Serialize};

use super::vlad::{TableHash, VocabularyInfo, install_bytes, read_info, resolve_bytes};

/// The tables directory's name for fine-tuned blocks.
pub const KIND: &str = "blocks";
/// The checkpoint's name for block `i` (0-based), as Hugging Face's `Dinov2Model` writes it.
pub const LAYER_PREFIX: &str = "encoder.layer.";
/// The checkpoint's prefix for the patch embedding, the class token and the position embeddings.
pub const EMBEDDING_PREFIX: &str = "embeddings.";

/// How an encoder configuration names fine-tuned blocks: the last `blocks` blocks of its readout
/// and, with `embedding`, the embedding before them (every block: `--trainable all`), the pinned
/// table `hash`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TunedRef {
    pub blocks: usize,
    pub embedding: bool,
    pub hash: TableHash,
}

impl TunedRef {
    /// The id's suffix after the readout: `+last2-1a2b3c4d`, or `+all7-1a2b3c4d` with the embedding.
    pub fn suffix(&self) -> String {
        let scope = if self.embedding { "all" } else { "last" };
        format!("+{scope}{}-{}", self.blocks, self.hash)
    }

    /// Parses what [`TunedRef::suffix`] writes, without its `+`.
    pub fn parse(text: &str) -> anyhow::Result<Self> {
        let form = || format!("{text:?} is not lastK-HASH or allK-HASH");
        let (embedding, rest) = match (text.strip_prefix("last"), text.strip_prefix("all")) {
            (Some(rest), _) => (false, rest),
            (None, Some(rest)) => (true, rest),
            (None, None) => bail!(form()),
        };
        let (blocks, hash) = rest.split_once('-').with_context(form)?;
        Ok(Self {
            blocks: blocks.parse().with_context(|| format!("blocks in {text:?}"))?,
            embedding,
            hash: TableHash::parse(hash)?,
        })
    }
}

/// The file's `panoloc` metadata entry.
#[derive(Serialize, Deserialize)]
struct Metadata {
    readout: String,
    blocks: usize,
    /// Left out when false, so that files of blocks alone keep their bytes, and so their hash.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    embedding: bool,
    fitted_with: String,
}

/// The trained tensors of the last `blocks` blocks of `info.readout` (and of the embedding, with
/// `embedding`), by checkpoint name.
#[derive(Debug, Clone)]
pub struct TunedBlocks {
    pub blocks: usize,
    pub embedding: bool,
    /// Name to (shape, values), in name order so the bytes are deterministic.
    pub tensors: BTreeMap<String, (Vec<usize>, Vec<f32>)>,
    pub info: VocabularyInfo,
    pub hash: TableHash,
}

impl TunedBlocks {
    /// The pinned file's bytes: deterministic for the same tensors and info.
    pub fn to_bytes(
        blocks: usize,
        embedding: bool,
        tensors: &BTreeMap<String, (Vec<usize>, Vec<f32>)>,
        info: &VocabularyInfo,
    ) -> anyhow::Result<Vec<u8>> {
        if blocks == 0 || tensors.is_empty() {
            bail!("fine-tuned blocks need at least one block and one tensor");
        }
        let mut raw = Vec::with_capacity(tensors.len());
        for (name, (shape, values)) in tensors {
            if !is_tuned_name(name, embedding) || shape.iter().product::<usize>() != values.len() {
                bail!(
                    "{name}: a fine-tuned tensor must be a block's{}, with as many values as its shape {shape:?}",
                    if embedding { " or the embedding's" } else { "" }
                );
            }
            raw.push((name, shape, values.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>()));
        }
        let views = raw
            .iter()
            .map(|(name, shape, bytes)| Ok((name.as_str(), TensorView::new(Dtype::F32, shape.to_vec(), bytes)?)))
            .collect::<anyhow::Result<Vec<_>>>()?;
        // One metadata entry: a map of several would serialise in a random order, and so hash.
        let metadata =
            Metadata { readout: info.readout.clone(), blocks, embedding, fitted_with: info.fitted_with.clone() };
        let metadata = HashMap::from([("panoloc".to_string(), serde_json::to_string(&metadata)?)]);
        Ok(safetensors::serialize(views, Some(metadata))?)
    }

    pub fn from_bytes(bytes: &[u8]) -> anyhow::Result<Self> {
        let tensors = SafeTensors::deserialize(bytes)?;
        let Metadata { readout, blocks, embedding, fitted_with } =
            serde_json::from_str(&read_info(bytes)?).context("fine-tuned blocks' metadata")?;
        let mut out = BTreeMap::new();
        for (name, view) in tensors.tensors() {
            if !is_tuned_name(&name, embedding) || view.dtype() != Dtype::F32 {
                bail!("{name} is not an f32 tensor of a DINOv2 block{}", if embedding { " or embedding" } else { "" });
            }
            let values = view.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
            out.insert(name, (view.shape().to_vec(), values));
        }
        let info = VocabularyInfo { readout, fitted_with };
        Ok(Self { blocks, embedding, tensors: out, info, hash: TableHash::of(bytes) })
    }

    /// Whether `bytes` hold fine-tuned blocks (rather than a head, a layer or an exponent).
    pub fn is_blocks_file(bytes: &[u8]) -> bool {
        SafeTensors::deserialize(bytes).is_ok_and(|t| t.names().iter().any(|n| n.starts_with(LAYER_PREFIX)))
    }

    pub fn reference(&self) -> TunedRef {
        TunedRef { blocks: self.blocks, embedding: self.embedding, hash: self.hash }
    }

    /// The blocks of this hash from the tables directory (none is compiled in).
    pub fn resolve(hash: TableHash) -> anyhow::Result<Arc<Self>> {
        Ok(Arc::new(Self::from_bytes(&resolve_bytes(&[], KIND, hash)?)?))
    }

    /// Writes the bytes into the tables directory under their hash and returns the blocks.
    pub fn install_bytes(bytes: &[u8]) -> anyhow::Result<Self> {
        let tuned = Self::from_bytes(bytes)?;
        install_bytes(KIND, tuned.hash, bytes)?;
        Ok(tuned)
    }

    /// `base` with these tensors in place of the pinned ones of the same names; every other name
    /// still reads from `base`. A tensor of another shape than the model asks for is refused.
    pub fn overlay<'a>(&self, base: VarBuilder<'a>) -> anyhow::Result<VarBuilder<'a>> {
        let device = base.device().clone();
        let tensors = self
            .tensors
            .iter()
            .map(|(name, (shape, values))| Ok((name.clone(), Tensor::from_slice(values, shape.as_slice(), &device)?)))
            .collect::<candle_core::Result<HashMap<_, _>>>()?;
        let dtype = base.dtype();
        Ok(VarBuilder::from_backend(Box::new(Overlay { tensors, base }), dtype, device))
    }
}

/// Whether `name` is a tensor that fine-tuning writes: a block's, or with `embedding` the embedding's.
fn is_tuned_name(name: &str, embedding: bool) -> bool {
    name.starts_with(LAYER_PREFIX) || (embedding && name.starts_with(EMBEDDING_PREFIX))
}

/// A `VarBuilder` backend that answers some names itself and passes the rest to another.
struct Overlay<'a> {
    tensors: HashMap<String, Tensor>,
    base: VarBuilder<'a>,
}

impl SimpleBackend for Overlay<'_> {
    fn get(&self, shape: Shape, name: &str, hints: Init, dtype: DType, _: &Device) -> candle_core::Result<Tensor> {
        match self.tensors.get(name) {
            Some(tensor) if tensor.shape() != &shape => Err(candle_core::Error::UnexpectedShape {
                msg: format!("fine-tuned {name}"),
                expected: shape,
                got: tensor.shape().clone(),
            }),
            Some(tensor) => tensor.to_dtype(dtype),
            None => self.base.get_with_hints_dtype(shape, name, hints, dtype),
        }
    }

    fn get_unchecked(&self, name: &str, dtype: DType, _: &Device) -> candle_core::Result<Tensor> {
        match self.tensors.get(name) {
            Some(tensor) => tensor.to_dtype(dtype),
            None => self.base.get_unchecked_dtype(name, dtype),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.tensors.contains_key(name) || self.base.contains_tensor(name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> TunedBlocks {
        let tensors = BTreeMap::from([
            ("encoder.layer.6.norm1.weight".to_string(), (vec![2], vec![1.5, -2.0])),
            ("encoder.layer.6.attention.attention.value.bias".to_string(), (vec![2], vec![0.25, 0.5])),
        ]);
        let info = VocabularyInfo { readout: "dinov2-s14.b7v".into(), fitted_with: "test".into() };
        TunedBlocks::from_bytes(&TunedBlocks::to_bytes(1, false, &tensors, &info).unwrap()).unwrap()
    }

    #[test]
    fn blocks_round_trip_and_name_their_hash() {
        let tuned = sample();
        let bytes = TunedBlocks::to_bytes(tuned.blocks, false, &tuned.tensors, &tuned.info).unwrap();
        assert!(TunedBlocks::is_blocks_file(&bytes));
        assert_eq!(TableHash::of(&bytes), tuned.hash, "the same tensors give the same bytes");
        assert_eq!(tuned.tensors["encoder.layer.6.norm1.weight"].1, [1.5, -2.0]);
        let reference = tuned.reference();
        assert_eq!(TunedRef::parse(&reference.suffix()[1..]).unwrap(), reference);
        assert!(TunedRef::parse("last-1a2b3c4d").is_err() && TunedRef::parse("first1-1a2b3c4d").is_err());
        let stray = BTreeMap::from([("embeddings.cls_token".to_string(), (vec![1], vec![0.0]))]);
        assert!(TunedBlocks::to_bytes(1, false, &stray, &tuned.info).is_err(), "the embedding only with `all`");
        let pooled = BTreeMap::from([("layernorm.weight".to_string(), (vec![1], vec![0.0]))]);
        assert!(TunedBlocks::to_bytes(1, true, &pooled, &tuned.info).is_err(), "the final norm is not trained");
    }

    #[test]
    fn the_embedding_travels_with_all_and_the_id_says_so() {
        let mut tensors = sample().tensors;
        tensors.insert("embeddings.cls_token".to_string(), (vec![1, 1, 2], vec![0.5, 0.75]));
        let info = VocabularyInfo { readout: "dinov2-s14.b7v".into(), fitted_with: "test".into() };
        let whole = TunedBlocks::from_bytes(&TunedBlocks::to_bytes(7, true, &tensors, &info).unwrap()).unwrap();
        assert!(whole.embedding && whole.tensors["embeddings.cls_token"].1 == [0.5, 0.75]);
        let reference = whole.reference();
        assert!(reference.suffix().starts_with("+all7-"), "{}", reference.suffix());
        assert_eq!(TunedRef::parse(&reference.suffix()[1..]).unwrap(), reference);
        // A file of blocks alone carries no embedding flag, so its bytes are as they always were.
        let blocks = TunedBlocks::to_bytes(1, false, &sample().tensors, &info).unwrap();
        assert!(!read_info(&blocks).unwrap().contains("embedding"));
    }

    #[test]
    fn the_overlay_replaces_its_tensors_and_passes_the_rest_through() {
        let dev = Device::Cpu;
        let base = HashMap::from([
            ("encoder.layer.6.norm1.weight".to_string(), Tensor::new(&[9f32, 9.0], &dev).unwrap()),
            ("encoder.layer.6.norm1.bias".to_string(), Tensor::new(&[3f32, 4.0], &dev).unwrap()),
        ]);
        let vb = sample().overlay(VarBuilder::from_tensors(base, DType::F32, &dev)).unwrap();
        let block = vb.pp("encoder.layer.6");
        assert_eq!(block.get(2, "norm1.weight").unwrap().to_vec1::<f32>().unwrap(), [1.5, -2.0]);
        assert_eq!(block.get(2, "norm1.bias").unwrap().to_vec1::<f32>().unwrap(), [3.0, 4.0]);
        assert!(block.get(3, "norm1.weight").is_err(), "another shape is refused");
        assert!(block.get(2, "norm2.weight").is_err(), "a name neither has");
    }
}
