//! Fine-tuning DINOv2 (`--trainable last-k-blocks K`, or `all`): the last K blocks of the
//! encoder's readout as variables, in candle ops so that they have gradients, over the cached
//! residual stream that enters the first of them; then the encoder's frozen readout and aggregator
//! (VLAD's hard assignment to its vocabulary, or a NetVLAD layer). `all` trains the embedding too
//! (patch projection, class token, position embeddings) and so runs from the cached pixels.
//!
//! The encoder runs DINOv2 through hand-written f32 kernels that have no autograd. This file is
//! the same embedding and block in candle ops; a test holds the two to the same descriptors. The
//! checkpoint is the trained tensors under the pinned checkpoint's names ([`TunedBlocks`]), which
//! the encoder loads over the pinned ones.
//!
//! With the value facet (the product default reads block 7's), the readout block's attention and
//! MLP never reach the descriptor: only its `norm1` and value projection train.

use std::collections::BTreeMap;
use std::sync::Arc;

use anyhow::{Context, bail};
use candle_core::{D, DType, Tensor, Var};
use candle_nn::VarBuilder;

use super::Model;
use super::data::{Cached, TrainingData};
use super::netvlad::{residual_vlad, soft_assignment, unit_rows};
use crate::encoder::dinov2::{
    DEPTH, EMBED_DIM, HEAD_DIM, HEADS, LAYER_NORM_EPS, MLP_DIM, PATCH_SIZE, POS_GRID, resize_positions,
};
use crate::encoder::netvlad::NetVlad;
use crate::encoder::tuned::{LAYER_PREFIX, TunedBlocks};
use crate::encoder::vlad::{Vocabulary, VocabularyInfo};
use crate::encoder::{Aggregator, EncoderConfig, EncoderId, Facet};
use crate::weights::ModelKind;

/// A block's tensors by their name inside `encoder.layer.{i}`, with their shapes.
const BLOCK_TENSORS: [(&str, &[usize]); 18] = [
    ("norm1.weight", &[EMBED_DIM]),
    ("norm1.bias", &[EMBED_DIM]),
    ("attention.attention.query.weight", &[EMBED_DIM, EMBED_DIM]),
    ("attention.attention.query.bias", &[EMBED_DIM]),
    ("attention.attention.key.weight", &[EMBED_DIM, EMBED_DIM]),
    ("attention.attention.key.bias", &[EMBED_DIM]),
    ("attention.attention.value.weight", &[EMBED_DIM, EMBED_DIM]),
    ("attention.attention.value.bias", &[EMBED_DIM]),
    ("attention.output.dense.weight", &[EMBED_DIM, EMBED_DIM]),
    ("attention.output.dense.bias", &[EMBED_DIM]),
    ("layer_scale1.lambda1", &[EMBED_DIM]),
    ("norm2.weight", &[EMBED_DIM]),
    ("norm2.bias", &[EMBED_DIM]),
    ("mlp.fc1.weight", &[MLP_DIM, EMBED_DIM]),
    ("mlp.fc1.bias", &[MLP_DIM]),
    ("mlp.fc2.weight", &[EMBED_DIM, MLP_DIM]),
    ("mlp.fc2.bias", &[EMBED_DIM]),
    ("layer_scale2.lambda1", &[EMBED_DIM]),
];

/// The embedding's tensors (trained by `all`), with their shapes.
const EMBEDDING_TENSORS: [(&str, &[usize]); 4] = [
    (PATCH_WEIGHT, &[EMBED_DIM, 3, PATCH_SIZE, PATCH_SIZE]),
    (PATCH_BIAS, &[EMBED_DIM]),
    (CLS_TOKEN, &[1, 1, EMBED_DIM]),
    (POSITIONS, &[1, 1 + POS_GRID * POS_GRID, EMBED_DIM]),
];
const PATCH_WEIGHT: &str = "embeddings.patch_embeddings.projection.weight";
const PATCH_BIAS: &str = "embeddings.patch_embeddings.projection.bias";
const CLS_TOKEN: &str = "embeddings.cls_token";
const POSITIONS: &str = "embeddings.position_embeddings";

/// The value facet's readout block uses these alone.
const VALUE_TENSORS: [&str; 4] =
    ["norm1.weight", "norm1.bias", "attention.attention.value.weight", "attention.attention.value.bias"];

/// The frozen aggregator over the readout's patch features.
pub enum Aggregation {
    /// Hard VLAD: each unit patch feature to its most similar centre, as `encoder::vlad` does.
    Vlad(Arc<Vocabulary>),
    NetVlad(Arc<NetVlad>),
}

impl Aggregation {
    /// The table `config`'s aggregator names; VLAD and NetVLAD only.
    pub fn resolve(config: &EncoderConfig) -> anyhow::Result<Self> {
        match config.aggregator {
            Aggregator::Vlad { vocab, .. } => Ok(Self::Vlad(Vocabulary::resolve(vocab)?)),
            Aggregator::NetVlad { layer, .. } => Ok(Self::NetVlad(NetVlad::resolve(layer)?)),
            other => bail!(
                "fine-tuning blocks trains through VLAD or NetVLAD; the encoder's aggregator is {} (its pooling \
                 has no gradient here)",
                other.id()
            ),
        }
    }
}

/// The last blocks of a DINOv2 readout (and, for `all`, the embedding before them), trainable,
/// with the frozen readout and aggregator after them.
pub struct LastBlocks {
    /// 0-based indices of the trained blocks, in order.
    layers: Vec<usize>,
    /// Whether the embedding trains too, so that the input is pixels rather than a residual stream.
    embedding: bool,
    /// Every trained tensor by its checkpoint name.
    vars: BTreeMap<String, Var>,
    /// The final LayerNorm (frozen), which the token facet reads through.
    final_norm: Option<(Tensor, Tensor)>,
    facet: Facet,
    /// The aggregator's tensors, frozen: centres [K, C], and NetVLAD's assignment [K, C] and [K].
    centres: Tensor,
    assignment: Option<(Tensor, Tensor)>,
    readout: String,
    /// The untrained encoder's id: what the cached residual streams must come from.
    base: EncoderId,
}

impl LastBlocks {
    /// The last `k` blocks of `config`'s readout, read from the pinned `weights`, ahead of
    /// `aggregation`.
    pub fn new(
        weights: VarBuilder,
        config: &EncoderConfig,
        k: usize,
        aggregation: &Aggregation,
    ) -> anyhow::Result<Self> {
        Self::build(weights, config, k, false, aggregation)
    }

    /// Every block `config`'s readout runs and the embedding before them (`--trainable all`).
    pub fn whole(weights: VarBuilder, config: &EncoderConfig, aggregation: &Aggregation) -> anyhow::Result<Self> {
        Self::build(weights, config, config.block.unwrap_or(DEPTH), true, aggregation)
    }

    fn build(
        weights: VarBuilder,
        config: &EncoderConfig,
        k: usize,
        embedding: bool,
        aggregation: &Aggregation,
    ) -> anyhow::Result<Self> {
        if config.model != ModelKind::Dinov2S14 {
            bail!("only DINOv2's blocks can be fine-tuned, not {}'s", config.model);
        }
        if config.whiten.is_some() || config.tuned.is_some() {
            bail!("fine-tuning starts from an encoder without a head or tuned blocks (give those as --init)");
        }
        let readout_block = config.block.unwrap_or(DEPTH);
        if k == 0 || k > readout_block {
            bail!("{} reads block {readout_block}: the last K blocks need K in 1..={readout_block}", config.readout());
        }
        let layers: Vec<usize> = (readout_block - k..readout_block).collect();
        let mut vars = BTreeMap::new();
        let mut train = |name: String, shape: &[usize]| -> anyhow::Result<()> {
            let tensor = weights.get(shape, &name).with_context(|| format!("reading {name}"))?;
            vars.insert(name, Var::from_tensor(&tensor.to_dtype(DType::F32)?)?);
            Ok(())
        };
        if embedding {
            for (name, shape) in EMBEDDING_TENSORS {
                train(name.to_string(), shape)?;
            }
        }
        for &layer in &layers {
            let value_only = config.facet == Facet::Value && layer + 1 == readout_block;
            for (name, shape) in BLOCK_TENSORS {
                if value_only && !VALUE_TENSORS.contains(&name) {
                    continue;
                }
                train(format!("{LAYER_PREFIX}{layer}.{name}"), shape)?;
            }
        }
        let final_norm = match config.facet {
            Facet::Token => {
                Some((weights.get(EMBED_DIM, "layernorm.weight")?, weights.get(EMBED_DIM, "layernorm.bias")?))
            }
            Facet::Value => None,
        };
        let device = weights.device().clone();
        let (centres, assignment, table_readout, channels) = match aggregation {
            Aggregation::Vlad(vocab) => (
                Tensor::from_slice(&vocab.centres, (vocab.k, vocab.dim), &device)?,
                None,
                &vocab.info.readout,
                vocab.dim,
            ),
            Aggregation::NetVlad(layer) => {
                let weight = Tensor::from_slice(&layer.weight, (layer.k, layer.dim), &device)?;
                let bias = Tensor::from_slice(&layer.bias, layer.k, &device)?;
                let centres = Tensor::from_slice(&layer.centres, (layer.k, layer.dim), &device)?;
                (centres, Some((weight, bias)), &layer.info.readout, layer.dim)
            }
        };
        if *table_readout != config.readout() || channels != EMBED_DIM {
            bail!(
                "the aggregator's table is {channels}-d on {table_readout}, not {EMBED_DIM}-d on {}",
                config.readout()
            );
        }
        Ok(Self {
            layers,
            embedding,
            vars,
            final_norm,
            facet: config.facet,
            centres,
            assignment,
            readout: config.readout(),
            base: config.id(),
        })
    }

    /// What the training data must cache: the residual stream entering the first trained block,
    /// or with the embedding the pixels.
    pub fn cached(&self) -> Cached {
        match self.embedding {
            true => Cached::Pixels,
            false => Cached::Hidden { block: self.layers[0] + 1 },
        }
    }

    /// A pass over the variables (`graph`, for the loss) or over detached copies of them.
    fn pass(&self, graph: bool) -> Pass<'_> {
        let tensors = self
            .vars
            .iter()
            .map(|(name, var)| (name.as_str(), if graph { var.as_tensor().clone() } else { var.as_tensor().detach() }))
            .collect();
        Pass { model: self, tensors }
    }

    /// The frozen aggregator over patch features [n, positions, 384]: [n, K * 384].
    fn aggregate(&self, patches: &Tensor) -> candle_core::Result<Tensor> {
        let (n, positions, channels) = patches.dims3()?;
        let k = self.centres.dim(0)?;
        let x = unit_rows(patches)?;
        let assignment = match &self.assignment {
            Some((weight, bias)) => soft_assignment(&x, weight, bias)?,
            // The nearest centre by dot product, as one-hot rows: a choice, with no gradient.
            None => {
                let flat = x.detach().reshape((n * positions, channels))?;
                let nearest = flat.matmul(&self.centres.t()?)?.argmax_keepdim(D::Minus1)?;
                let ids = Tensor::arange(0u32, k as u32, x.device())?.unsqueeze(0)?;
                ids.broadcast_eq(&nearest)?.to_dtype(DType::F32)?.reshape((n, positions, k))?
            }
        };
        residual_vlad(&x, &assignment, &self.centres)
    }

    fn values(var: &Var) -> candle_core::Result<(Vec<usize>, Vec<f32>)> {
        Ok((var.dims().to_vec(), var.as_tensor().flatten_all()?.to_vec1::<f32>()?))
    }
}

impl Model for LastBlocks {
    /// The residual stream entering the first trained block [n, tokens, 384] (or with the
    /// embedding, pixels [n, 3, H, W]) to descriptors.
    fn forward(&self, input: &Tensor) -> candle_core::Result<Tensor> {
        self.pass(true).forward(input)
    }

    /// Without a graph, so that each block's activations are freed once the next has them: with
    /// one, a refresh over hundreds of windows through seven blocks kept them all (24 GiB ran out).
    fn infer(&self, input: &Tensor) -> candle_core::Result<Tensor> {
        self.pass(false).forward(input)
    }

    fn trainable(&self) -> Vec<Var> {
        self.vars.values().cloned().collect()
    }

    fn to_bytes(&self, fitted_with: String) -> anyhow::Result<Vec<u8>> {
        let tensors = self
            .vars
            .iter()
            .map(|(name, var)| Ok((name.clone(), Self::values(var)?)))
            .collect::<anyhow::Result<_>>()?;
        let info = VocabularyInfo { readout: self.readout.clone(), fitted_with };
        TunedBlocks::to_bytes(self.layers.len(), self.embedding, &tensors, &info)
    }

    fn load(&self, bytes: &[u8]) -> anyhow::Result<()> {
        let tuned = TunedBlocks::from_bytes(bytes)?;
        let names_match = tuned.tensors.keys().eq(self.vars.keys());
        let scope = |embedding: bool| if embedding { " and the embedding" } else { "" };
        if tuned.info.readout != self.readout
            || tuned.blocks != self.layers.len()
            || tuned.embedding != self.embedding
            || !names_match
        {
            bail!(
                "the checkpoint holds the last {} blocks{} of {}, not the last {}{} of {}",
                tuned.blocks,
                scope(tuned.embedding),
                tuned.info.readout,
                self.layers.len(),
                scope(self.embedding),
                self.readout
            );
        }
        for (name, (shape, values)) in &tuned.tensors {
            let var = &self.vars[name];
            if var.dims() != shape.as_slice() {
                bail!("{name} is {shape:?} in the checkpoint, {:?} here", var.dims());
            }
            var.set(&Tensor::from_slice(values, shape.as_slice(), var.device())?)?;
        }
        Ok(())
    }

    fn name(&self) -> &'static str {
        if self.embedding { "all" } else { "last-k-blocks" }
    }

    /// The untrained encoder's residual streams entering the first trained block, or its pixels.
    fn check_data(&self, data: &TrainingData) -> anyhow::Result<()> {
        let wanted = self.cached();
        let shaped = match wanted {
            Cached::Pixels => data.item_shape.len() == 3 && data.item_shape[0] == 3,
            _ => data.item_shape.get(1) == Some(&EMBED_DIM),
        };
        if data.encoder != self.base || data.cached != wanted || !shaped {
            bail!(
                "the blocks train on {}'s {wanted:?}; the training data is {:?} {:?} of {}",
                self.base,
                data.cached,
                data.item_shape,
                data.encoder
            );
        }
        Ok(())
    }

    /// A block over every window of a batch's panoramas costs minutes a step on 2 cores.
    fn reselects_windows(&self) -> bool {
        false
    }
}

/// One forward pass over the trained tensors: the variables themselves, so that the loss has a
/// graph to them, or detached copies, so that it has none.
struct Pass<'a> {
    model: &'a LastBlocks,
    tensors: BTreeMap<&'a str, Tensor>,
}

impl Pass<'_> {
    fn forward(&self, input: &Tensor) -> candle_core::Result<Tensor> {
        let model = self.model;
        let (last, before) = model.layers.split_last().expect("at least one block");
        let mut x = if model.embedding { self.embed(input)? } else { input.clone() };
        for &layer in before {
            x = self.block(layer, &x)?;
        }
        let tokens = x.dim(1)?;
        let readout = match (&model.facet, &model.final_norm) {
            (Facet::Value, _) => self.linear(*last, "attention.attention.value", &self.norm(*last, "norm1", &x)?)?,
            (Facet::Token, Some((weight, bias))) => {
                candle_nn::ops::layer_norm_slow(&self.block(*last, &x)?, weight, bias, LAYER_NORM_EPS)?
            }
            (Facet::Token, None) => unreachable!("loaded with the token facet"),
        };
        model.aggregate(&readout.narrow(1, 1, tokens - 1)?)
    }

    fn var(&self, layer: usize, name: &str) -> &Tensor {
        self.named(&format!("{LAYER_PREFIX}{layer}.{name}"))
    }

    fn named(&self, name: &str) -> &Tensor {
        &self.tensors[name]
    }

    /// Pixels [n, 3, H, W] to the residual stream entering block 1 [n, 1 + patches, 384], as
    /// `encoder::dinov2` embeds them: the patch projection as a product over unrolled patches,
    /// then the class token and the position grid resized bicubically to the patch grid.
    fn embed(&self, pixels: &Tensor) -> candle_core::Result<Tensor> {
        let (n, channels, height, width) = pixels.dims4()?;
        let (rows, cols) = (height / PATCH_SIZE, width / PATCH_SIZE);
        let patches = rows * cols;
        let inputs = channels * PATCH_SIZE * PATCH_SIZE;
        // Each patch's pixels in the convolution weight's (channel, y, x) order.
        let unrolled = pixels
            .reshape((n, channels, rows, PATCH_SIZE, cols, PATCH_SIZE))?
            .permute((0, 2, 4, 1, 3, 5))?
            .contiguous()?
            .reshape((n * patches, inputs))?;
        let weight = self.named(PATCH_WEIGHT).reshape((EMBED_DIM, inputs))?;
        let embedded = unrolled.matmul(&weight.t()?)?.broadcast_add(self.named(PATCH_BIAS))?;
        let positions = self.named(POSITIONS);
        let resized = resize_positions(&positions.narrow(1, 1, POS_GRID * POS_GRID)?, (rows, cols))?;
        let embedded = embedded.reshape((n, patches, EMBED_DIM))?.broadcast_add(&resized.unsqueeze(0)?)?;
        let cls = (self.named(CLS_TOKEN) + positions.narrow(1, 0, 1)?)?.broadcast_as((n, 1, EMBED_DIM))?;
        Tensor::cat(&[&cls.contiguous()?, &embedded], 1)
    }

    fn norm(&self, layer: usize, which: &str, x: &Tensor) -> candle_core::Result<Tensor> {
        let (weight, bias) = (self.var(layer, &format!("{which}.weight")), self.var(layer, &format!("{which}.bias")));
        candle_nn::ops::layer_norm_slow(x, weight, bias, LAYER_NORM_EPS)
    }

    fn linear(&self, layer: usize, name: &str, x: &Tensor) -> candle_core::Result<Tensor> {
        let (weight, bias) = (self.var(layer, &format!("{name}.weight")), self.var(layer, &format!("{name}.bias")));
        let (n, tokens, inputs) = x.dims3()?;
        let out = weight.dim(0)?;
        x.reshape((n * tokens, inputs))?.matmul(&weight.t()?)?.broadcast_add(bias)?.reshape((n, tokens, out))
    }

    /// One pre-norm block with layer scale on the residual stream [n, tokens, 384], as
    /// `encoder::dinov2` runs it.
    fn block(&self, layer: usize, x: &Tensor) -> candle_core::Result<Tensor> {
        let (n, tokens, _) = x.dims3()?;
        let h = self.norm(layer, "norm1", x)?;
        let heads = |name: &str| -> candle_core::Result<Tensor> {
            let projected = self.linear(layer, &format!("attention.attention.{name}"), &h)?;
            projected.reshape((n, tokens, HEADS, HEAD_DIM))?.transpose(1, 2)?.contiguous()
        };
        let (q, k, v) = ((heads("query")? * (HEAD_DIM as f64).powf(-0.5))?, heads("key")?, heads("value")?);
        let weights = candle_nn::ops::softmax(&q.matmul(&k.t()?)?, D::Minus1)?;
        let attended = weights.matmul(&v)?.transpose(1, 2)?.reshape((n, tokens, EMBED_DIM))?;
        let attended = self.linear(layer, "attention.output.dense", &attended)?;
        let x = (x + attended.broadcast_mul(self.var(layer, "layer_scale1.lambda1"))?)?;
        let h = self.linear(layer, "mlp.fc1", &self.norm(layer, "norm2", &x)?)?.gelu_erf()?;
        let h = self.linear(layer, "mlp.fc2", &h)?;
        x + h.broadcast_mul(self.var(layer, "layer_scale2.lambda1"))?
    }
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use candle_core::Device;

    use super::*;
    use crate::encoder::dinov2::{Dinov2, PATCH_SIZE};
    use crate::encoder::vlad::{TableHash, normalise, vlad_batch};
    use crate::rng::Rng;

    fn draw(rng: &mut Rng, n: usize, scale: f64) -> Vec<f32> {
        (0..n).map(|_| ((rng.next_f64() - 0.5) * 2.0 * scale) as f32).collect()
    }

    /// A DINOv2 of random weights at about the pinned one's scales, under the checkpoint's names.
    fn random_weights(seed: u64) -> HashMap<String, Tensor> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(seed);
        let mut map = HashMap::new();
        let mut put = |name: String, shape: &[usize], scale: f64, offset: f32| {
            let values: Vec<f32> = draw(&mut rng, shape.iter().product(), scale).iter().map(|v| v + offset).collect();
            map.insert(name, Tensor::from_vec(values, shape, &dev).unwrap());
        };
        put("embeddings.patch_embeddings.projection.weight".into(), &[EMBED_DIM, 3, PATCH_SIZE, PATCH_SIZE], 0.05, 0.0);
        put("embeddings.patch_embeddings.projection.bias".into(), &[EMBED_DIM], 0.1, 0.0);
        put("embeddings.cls_token".into(), &[1, 1, EMBED_DIM], 1.0, 0.0);
        put("embeddings.position_embeddings".into(), &[1, 1 + 37 * 37, EMBED_DIM], 0.5, 0.0);
        for layer in 0..DEPTH {
            for (name, shape) in BLOCK_TENSORS {
                let (scale, offset) = match name {
                    n if n.starts_with("layer_scale") => (0.1, 0.3),
                    n if n.starts_with("norm") && n.ends_with("weight") => (0.1, 1.0),
                    n if n.ends_with("weight") => (0.08, 0.0),
                    _ => (0.05, 0.0),
                };
                put(format!("{LAYER_PREFIX}{layer}.{name}"), shape, scale, offset);
            }
        }
        put("layernorm.weight".into(), &[EMBED_DIM], 0.1, 1.0);
        put("layernorm.bias".into(), &[EMBED_DIM], 0.1, 0.0);
        map
    }

    fn config(block: usize, facet: Facet) -> EncoderConfig {
        let mut config = EncoderConfig::default_for(ModelKind::Dinov2S14);
        config.block = Some(block);
        config.facet = facet;
        config.aggregator = Aggregator::Vlad { k: 4, vocab: TableHash(0) };
        config
    }

    fn vocabulary(readout: String) -> Arc<Vocabulary> {
        let mut centres = draw(&mut Rng::new(9), 4 * EMBED_DIM, 1.0);
        centres.chunks_exact_mut(EMBED_DIM).for_each(normalise);
        let info = VocabularyInfo { readout, fitted_with: String::new() };
        Arc::new(Vocabulary { k: 4, dim: EMBED_DIM, centres, info, hash: TableHash(0) })
    }

    /// Moves every trained tensor off its start, as training does.
    fn perturb(model: &LastBlocks, seed: u64) {
        let mut rng = Rng::new(seed);
        for var in model.trainable() {
            let noise = Tensor::from_vec(draw(&mut rng, var.elem_count(), 0.05), var.shape(), var.device()).unwrap();
            var.set(&(var.as_tensor() + noise).unwrap()).unwrap();
        }
    }

    /// Two 42x28 images: 3x2 patches, 7 tokens, so the 37x37 position grid is resized.
    fn images() -> Tensor {
        Tensor::from_vec(draw(&mut Rng::new(2), 2 * 3 * 42 * 28, 1.5), (2, 3, 42, 28), &Device::Cpu).unwrap()
    }

    /// Asserts that `model`'s descriptors of `input` are what the encoder's kernels give for
    /// `images` with `model`'s checkpoint loaded over `base`.
    fn assert_encoder_agrees(model: &LastBlocks, input: &Tensor, base: VarBuilder, config: &EncoderConfig) {
        let Aggregator::Vlad { .. } = config.aggregator else { unreachable!("the tests aggregate with VLAD") };
        let vocab = vocabulary(config.readout());
        let block = config.block.unwrap();
        let trained = model.forward(input).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(model.infer(input).unwrap().to_vec2::<f32>().unwrap(), trained, "mining's pass is training's");
        let tuned = TunedBlocks::from_bytes(&model.to_bytes("test".into()).unwrap()).unwrap();
        let encoder = Dinov2::load_facet(tuned.overlay(base).unwrap(), Some(block), config.facet).unwrap();
        let (_, patches, _) = match config.facet {
            Facet::Value => encoder.forward_value(&images(), block).unwrap(),
            Facet::Token => encoder.forward_tokens(&images(), Some(block)).unwrap(),
        };
        let applied = vlad_batch(&patches.flatten_all().unwrap().to_vec1::<f32>().unwrap(), 2, &vocab);
        for (row, expected) in trained.iter().zip(applied.chunks_exact(4 * EMBED_DIM)) {
            let cosine: f32 = row.iter().zip(expected).map(|(a, b)| a * b).sum();
            let worst = row.iter().zip(expected).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            assert!(cosine > 0.99999 && worst < 1e-4, "{}: cosine {cosine}, worst {worst}", tuned.reference().suffix());
        }
    }

    #[test]
    fn the_trained_blocks_give_what_the_encoder_computes_with_them() {
        let dev = Device::Cpu;
        let weights = random_weights(1);
        for (facet, k) in [(Facet::Value, 2), (Facet::Token, 1), (Facet::Token, 3)] {
            let config = config(4, facet);
            let base = VarBuilder::from_tensors(weights.clone(), DType::F32, &dev);
            let model =
                LastBlocks::new(base.clone(), &config, k, &Aggregation::Vlad(vocabulary(config.readout()))).unwrap();
            assert_eq!(model.cached(), Cached::Hidden { block: 4 - k + 1 });
            perturb(&model, 3);
            let hidden = Dinov2::load(base.clone(), None).unwrap().hidden_entering(&images(), 4 - k + 1).unwrap();
            assert_encoder_agrees(&model, &hidden, base, &config);
        }
    }

    #[test]
    fn the_whole_backbone_gives_what_the_encoder_computes_with_it() {
        let dev = Device::Cpu;
        let weights = random_weights(11);
        for facet in [Facet::Value, Facet::Token] {
            let config = config(3, facet);
            let base = VarBuilder::from_tensors(weights.clone(), DType::F32, &dev);
            let model =
                LastBlocks::whole(base.clone(), &config, &Aggregation::Vlad(vocabulary(config.readout()))).unwrap();
            assert_eq!(model.cached(), Cached::Pixels);
            assert!(EMBEDDING_TENSORS.iter().all(|(name, _)| model.vars.contains_key(*name)));
            perturb(&model, 12);
            assert_encoder_agrees(&model, &images(), base, &config);
        }
    }

    #[test]
    fn gradients_reach_the_embedding_with_all() {
        let dev = Device::Cpu;
        let base = VarBuilder::from_tensors(random_weights(13), DType::F32, &dev);
        let config = config(2, Facet::Value);
        let model = LastBlocks::whole(base, &config, &Aggregation::Vlad(vocabulary(config.readout()))).unwrap();
        // The embedding, block 1 whole, and block 2's norm1 and value projection.
        assert_eq!(model.vars.len(), EMBEDDING_TENSORS.len() + 18 + VALUE_TENSORS.len());
        let loss = model.forward(&images()).unwrap().sqr().unwrap().narrow(1, 0, EMBED_DIM).unwrap().sum_all().unwrap();
        assert_only_the_trained_tensors_learn(&model, &loss);
    }

    /// Every trained tensor gets a nonzero gradient of `loss`, and the vocabulary none. (An input
    /// that is not a `Var`, such as a cached stream, is still handed one by candle, which nothing
    /// applies.)
    fn assert_only_the_trained_tensors_learn(model: &LastBlocks, loss: &Tensor) {
        let grads = loss.backward().unwrap();
        for (name, var) in &model.vars {
            let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("{name} gets no gradient"));
            let norm = g.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(norm > 0.0, "{name}: gradient norm {norm}");
        }
        assert!(grads.get(&model.centres).is_none(), "the vocabulary is frozen");
    }

    #[test]
    fn gradients_reach_the_trained_blocks_and_nothing_else() {
        let dev = Device::Cpu;
        let base = VarBuilder::from_tensors(random_weights(4), DType::F32, &dev);
        let config = config(3, Facet::Value);
        let model = LastBlocks::new(base, &config, 2, &Aggregation::Vlad(vocabulary(config.readout()))).unwrap();
        // Block 2 whole, and block 3's norm1 and value projection only.
        assert_eq!(model.vars.len(), 18 + VALUE_TENSORS.len());
        assert!(model.vars.keys().all(|n| n.starts_with("encoder.layer.1.") || n.starts_with("encoder.layer.2.")));
        let hidden = Tensor::from_vec(draw(&mut Rng::new(5), 3 * 7 * EMBED_DIM, 1.0), (3, 7, EMBED_DIM), &dev).unwrap();
        let descriptors = model.forward(&hidden).unwrap();
        let target =
            Tensor::from_vec(draw(&mut Rng::new(6), 3 * 4 * EMBED_DIM, 1.0), (3, 4 * EMBED_DIM), &dev).unwrap();
        let loss = (descriptors - target).unwrap().sqr().unwrap().sum_all().unwrap();
        assert_only_the_trained_tensors_learn(&model, &loss);
    }

    #[test]
    fn a_checkpoint_loads_back_and_another_shape_is_refused() {
        let dev = Device::Cpu;
        let base = VarBuilder::from_tensors(random_weights(7), DType::F32, &dev);
        let config = config(3, Facet::Value);
        let aggregation = Aggregation::Vlad(vocabulary(config.readout()));
        let model = LastBlocks::new(base.clone(), &config, 2, &aggregation).unwrap();
        perturb(&model, 8);
        let bytes = model.to_bytes("test".into()).unwrap();
        let fresh = LastBlocks::new(base.clone(), &config, 2, &aggregation).unwrap();
        fresh.load(&bytes).unwrap();
        for (name, var) in &model.vars {
            let restored = fresh.vars[name].as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert_eq!(restored, var.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap(), "{name}");
        }
        let one = LastBlocks::new(base.clone(), &config, 1, &aggregation).unwrap();
        assert!(one.load(&bytes).is_err(), "two blocks do not load into one");
        let whole = LastBlocks::whole(base.clone(), &config, &aggregation).unwrap();
        let three = LastBlocks::new(base.clone(), &config, 3, &aggregation).unwrap();
        assert!(whole.load(&three.to_bytes("test".into()).unwrap()).is_err(), "the blocks alone are not `all`");
        assert!(three.load(&whole.to_bytes("test".into()).unwrap()).is_err(), "`all` is not the blocks alone");
        assert!(LastBlocks::new(base.clone(), &config, 4, &aggregation).is_err(), "block 3 has no last 4");
        let mut gem = config;
        gem.aggregator = Aggregator::Gem { p: 3.0 };
        assert!(Aggregation::resolve(&gem).is_err(), "GeM's pooling has no gradient here");
    }
}
