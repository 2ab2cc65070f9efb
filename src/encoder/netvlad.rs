//! NetVLAD (Arandjelović et al. 2016): VLAD with a soft assignment that training can move.
//!
//! Each patch feature x is L2-normalised, as for [`super::vlad`], and assigned to every centre k
//! with the weight a_k(x) = softmax_k(w_k · x + b_k). The residuals are summed per centre,
//! V_k = Σ_x a_k(x) (x - c_k), each V_k is L2-normalised, and the K x D whole is flattened and
//! L2-normalised. With w_k = 2α c_k, b_k = -α ||c_k||² and a large α this is the hard VLAD of the
//! centres c, which is where `panoloc train --trainable netvlad` starts.
//!
//! A trained layer is a table file (`centres` [K, D], `assign_weight` [K, D], `assign_bias` [K] and
//! a `panoloc` metadata entry naming the readout it runs on), pinned by hash like a vocabulary:
//! `netvlad32-1a2b3c4d` in the encoder id, `netvlad-1a2b3c4d.safetensors` in the tables directory.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use anyhow::{Context, bail};
use rayon::prelude::*;
use safetensors::{Dtype, SafeTensors, tensor::TensorView};

use super::vlad::{
    TableHash, Vocabulary, VocabularyInfo, install_bytes, normalise, read_f32, read_info, resolve_bytes,
};

/// The tables directory's name for NetVLAD layers.
pub const KIND: &str = "netvlad";

/// A NetVLAD layer: K centres and their assignment over D-dimensional patch features.
#[derive(Debug, Clone)]
pub struct NetVlad {
    pub k: usize,
    pub dim: usize,
    /// [k * dim]: the residuals' centres c_k.
    pub centres: Vec<f32>,
    /// [k * dim]: the assignment's w_k.
    pub weight: Vec<f32>,
    /// [k]: the assignment's b_k.
    pub bias: Vec<f32>,
    /// The readout it runs on and how it was trained (a vocabulary's metadata, same fields).
    pub info: VocabularyInfo,
    pub hash: TableHash,
}

impl NetVlad {
    /// The layer that starts as `vocab`'s hard VLAD: w_k = 2α c_k, b_k = -α ||c_k||².
    pub fn from_vocabulary(vocab: &Vocabulary, alpha: f32, fitted_with: String) -> anyhow::Result<Self> {
        let weight: Vec<f32> = vocab.centres.iter().map(|c| 2.0 * alpha * c).collect();
        let bias: Vec<f32> =
            vocab.centres.chunks_exact(vocab.dim).map(|c| -alpha * c.iter().map(|v| v * v).sum::<f32>()).collect();
        let info = VocabularyInfo { readout: vocab.info.readout.clone(), fitted_with };
        Self::from_bytes(&Self::to_bytes(&vocab.centres, &weight, &bias, &info)?)
    }

    /// The pinned file's bytes: deterministic for the same values and info.
    pub fn to_bytes(centres: &[f32], weight: &[f32], bias: &[f32], info: &VocabularyInfo) -> anyhow::Result<Vec<u8>> {
        let k = bias.len();
        if k == 0 || !centres.len().is_multiple_of(k) || weight.len() != centres.len() {
            bail!("a NetVLAD layer needs [K, D] centres and weights and K biases");
        }
        let dim = centres.len() / k;
        let bytes = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let (c, w, b) = (bytes(centres), bytes(weight), bytes(bias));
        let tensors = [
            ("assign_bias", TensorView::new(Dtype::F32, vec![k], &b)?),
            ("assign_weight", TensorView::new(Dtype::F32, vec![k, dim], &w)?),
            ("centres", TensorView::new(Dtype::F32, vec![k, dim], &c)?),
        ];
        let metadata = HashMap::from([("panoloc".to_string(), serde_json::to_string(info)?)]);
        Ok(safetensors::serialize(tensors, Some(metadata))?)
    }

    pub fn from_bytes(bytes: &[u8]) -> anyhow::Result<Self> {
        let (centres, shape) = read_f32(bytes, "centres")?;
        let [k, dim] = shape[..] else { bail!("NetVLAD centres must be [K, D], got {shape:?}") };
        let (weight, weight_shape) = read_f32(bytes, "assign_weight")?;
        let (bias, bias_shape) = read_f32(bytes, "assign_bias")?;
        if weight_shape != shape || bias_shape != [k] {
            bail!("NetVLAD assignment is {weight_shape:?} and {bias_shape:?}, not [{k}, {dim}] and [{k}]");
        }
        let info = serde_json::from_str(&read_info(bytes)?).context("NetVLAD metadata")?;
        Ok(Self { k, dim, centres, weight, bias, info, hash: TableHash::of(bytes) })
    }

    /// Whether `bytes` hold a NetVLAD layer (rather than a linear head).
    pub fn is_netvlad_file(bytes: &[u8]) -> bool {
        SafeTensors::deserialize(bytes).is_ok_and(|t| t.tensor("assign_weight").is_ok())
    }

    /// The layer of this hash from the tables directory (none is compiled in).
    pub fn resolve(hash: TableHash) -> anyhow::Result<Arc<Self>> {
        Ok(Arc::new(Self::from_bytes(&resolve_bytes(&[], KIND, hash)?)?))
    }

    /// Writes a layer's bytes into the tables directory under its hash and returns it.
    pub fn install_bytes(bytes: &[u8]) -> anyhow::Result<Self> {
        let layer = Self::from_bytes(bytes)?;
        install_bytes(KIND, layer.hash, bytes)?;
        Ok(layer)
    }

    pub fn install(path: &Path) -> anyhow::Result<Self> {
        let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        Self::install_bytes(&bytes).with_context(|| format!("reading {}", path.display()))
    }

    /// The descriptor of one image's `patches` [n * dim]: [k * dim], unit length (zero without
    /// patches).
    pub fn aggregate(&self, patches: &[f32]) -> Vec<f32> {
        let (k, dim) = (self.k, self.dim);
        let mut sums = vec![0f32; k * dim];
        let mut x = vec![0f32; dim];
        let mut logits = vec![0f32; k];
        for patch in patches.chunks_exact(dim) {
            x.copy_from_slice(patch);
            normalise(&mut x);
            for ((logit, w), b) in logits.iter_mut().zip(self.weight.chunks_exact(dim)).zip(&self.bias) {
                *logit = w.iter().zip(&x).map(|(a, v)| a * v).sum::<f32>() + b;
            }
            softmax(&mut logits);
            for ((sum, centre), &a) in sums.chunks_exact_mut(dim).zip(self.centres.chunks_exact(dim)).zip(&logits) {
                for ((s, &v), &c) in sum.iter_mut().zip(&x).zip(centre) {
                    *s += a * (v - c);
                }
            }
        }
        sums.chunks_exact_mut(dim).for_each(normalise);
        normalise(&mut sums);
        sums
    }

    /// The descriptors of a batch of images' patches [B * n * dim], one row [B * k * dim] per image.
    pub fn aggregate_batch(&self, patches: &[f32], images: usize) -> Vec<f32> {
        let per_image = (patches.len() / images.max(1)).max(1);
        let out: Vec<Vec<f32>> = patches.par_chunks(per_image).map(|p| self.aggregate(p)).collect();
        out.concat()
    }
}

/// The α at which the nearest centre's assignment is, on average, `ratio` times the second's for
/// `patches` [n * dim] (NetVLAD's initialisation): α = ln(ratio) / mean(d₂² - d₁²), with d₁, d₂
/// the distances of a normalised patch to its two nearest unit centres.
pub fn initial_alpha(patches: &[f32], vocab: &Vocabulary, ratio: f32) -> anyhow::Result<f32> {
    let dim = vocab.dim;
    if vocab.k < 2 || patches.is_empty() || !patches.len().is_multiple_of(dim) {
        bail!("the NetVLAD start needs 2 centres or more and whole {dim}-d patches");
    }
    let gaps: Vec<f64> = patches
        .par_chunks_exact(dim)
        .map(|patch| {
            let mut x = patch.to_vec();
            normalise(&mut x);
            let (mut first, mut second) = (f32::NEG_INFINITY, f32::NEG_INFINITY);
            for c in vocab.centres.chunks_exact(dim) {
                let dot: f32 = c.iter().zip(&x).map(|(a, b)| a * b).sum();
                if dot > first {
                    (first, second) = (dot, first);
                } else if dot > second {
                    second = dot;
                }
            }
            // ||x - c||² = 2 - 2 x·c for unit vectors.
            f64::from(2.0 * (first - second))
        })
        .collect();
    let mean = gaps.iter().sum::<f64>() / gaps.len() as f64;
    if mean <= 1e-9 {
        bail!("the patches are as near their second centre as their first; no α separates them");
    }
    Ok((f64::from(ratio).ln() / mean) as f32)
}

fn softmax(logits: &mut [f32]) {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut total = 0f32;
    for l in logits.iter_mut() {
        *l = (*l - max).exp();
        total += *l;
    }
    logits.iter_mut().for_each(|l| *l /= total);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::encoder::vlad::vlad;
    use crate::rng::Rng;

    fn random_vocab(k: usize, dim: usize, seed: u64) -> Vocabulary {
        let mut rng = Rng::new(seed);
        let mut centres: Vec<f32> = (0..k * dim).map(|_| rng.next_f64() as f32 - 0.5).collect();
        centres.chunks_exact_mut(dim).for_each(normalise);
        let info = VocabularyInfo { readout: "test".into(), fitted_with: String::new() };
        Vocabulary { k, dim, centres, info, hash: TableHash(0) }
    }

    #[test]
    fn a_sharp_start_is_the_hard_vlad_of_its_vocabulary() {
        let vocab = random_vocab(4, 6, 3);
        let mut rng = Rng::new(4);
        let patches: Vec<f32> = (0..20 * 6).map(|_| rng.next_f64() as f32 - 0.5).collect();
        let hard = vlad(&patches, &vocab);
        let sharp = NetVlad::from_vocabulary(&vocab, 1e4, String::new()).unwrap().aggregate(&patches);
        let cosine: f32 = hard.iter().zip(&sharp).map(|(a, b)| a * b).sum();
        assert!(cosine > 0.9999, "cosine {cosine}");
        // A soft start is a different descriptor, still of unit length.
        let soft = NetVlad::from_vocabulary(&vocab, 1.0, String::new()).unwrap().aggregate(&patches);
        let cosine: f32 = hard.iter().zip(&soft).map(|(a, b)| a * b).sum();
        assert!(cosine < 0.99, "cosine {cosine}");
        assert!((soft.iter().map(|v| v * v).sum::<f32>() - 1.0).abs() < 1e-5);
    }

    #[test]
    fn the_assignment_follows_its_formula() {
        // Two centres in 2-D, one patch along x: a = softmax(w · x + b).
        let info = VocabularyInfo { readout: "test".into(), fitted_with: String::new() };
        let bytes = NetVlad::to_bytes(&[1., 0., 0., 1.], &[2., 0., 0., 0.], &[0., 1.], &info).unwrap();
        let layer = NetVlad::from_bytes(&bytes).unwrap();
        let d = layer.aggregate(&[3., 0.]);
        // logits (2, 1): a = (e/(e+1), 1/(e+1)); residuals (0, 0) and (1, -1): V_0 = 0 stays zero.
        let r = std::f32::consts::FRAC_1_SQRT_2;
        let want = [0., 0., r, -r];
        assert!(d.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-6), "{d:?}");
        assert_eq!(NetVlad::from_bytes(&bytes).unwrap().hash, TableHash::of(&bytes));
        assert!(NetVlad::is_netvlad_file(&bytes));
        assert!(NetVlad::to_bytes(&[1., 0.], &[1.], &[0.], &info).is_err());
    }

    #[test]
    fn the_initial_alpha_sets_the_first_to_second_ratio() {
        let vocab = random_vocab(8, 5, 1);
        let mut rng = Rng::new(2);
        let patches: Vec<f32> = (0..200 * 5).map(|_| rng.next_f64() as f32 - 0.5).collect();
        let alpha = initial_alpha(&patches, &vocab, 100.0).unwrap();
        assert!(alpha > 0.0 && alpha.is_finite());
        let twice = initial_alpha(&patches, &vocab, 10_000.0).unwrap();
        assert!((twice / alpha - 2.0).abs() < 1e-4, "ln(100²) = 2 ln(100)");
        assert!(initial_alpha(&[], &vocab, 100.0).is_err());
    }
}
