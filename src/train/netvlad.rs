//! The trainable NetVLAD layer (`--trainable netvlad`): the soft-assignment VLAD of
//! [`crate::encoder::netvlad`] over the frozen backbone's patch features, with its centres,
//! assignment weights and biases as variables. It starts from the k-means vocabulary's hard VLAD
//! (NetVLAD's α initialisation) and is saved as the table the encoder applies.

use candle_core::{D, Device, Tensor, Var};

use super::Model;
use super::data::TrainingData;
use crate::encoder::netvlad::NetVlad;
use crate::encoder::vlad::VocabularyInfo;

pub struct NetVladLayer {
    /// [K, C]: the residuals' centres.
    centres: Var,
    /// [K, C] and [K]: the soft assignment's logits w_k · x + b_k.
    weight: Var,
    bias: Var,
    /// The readout the layer runs on (the table's metadata).
    readout: String,
}

impl NetVladLayer {
    pub fn from_table(table: &NetVlad, device: &Device) -> candle_core::Result<Self> {
        let matrix = |values: &[f32]| Tensor::from_slice(values, (table.k, table.dim), device);
        Ok(Self {
            centres: Var::from_tensor(&matrix(&table.centres)?)?,
            weight: Var::from_tensor(&matrix(&table.weight)?)?,
            bias: Var::from_tensor(&Tensor::from_slice(&table.bias, table.k, device)?)?,
            readout: table.info.readout.clone(),
        })
    }

    fn values(var: &Var) -> candle_core::Result<Vec<f32>> {
        var.as_tensor().flatten_all()?.to_vec1::<f32>()
    }
}

/// Divides by the L2 norm along the last axis; the floor keeps a zero row's gradient finite.
pub(crate) fn unit_rows(x: &Tensor) -> candle_core::Result<Tensor> {
    x.broadcast_div(&(x.sqr()?.sum_keepdim(D::Minus1)? + 1e-24)?.sqrt()?)
}

/// VLAD's residual sums of unit features `x` [n, tokens, C] under `assignment` [n, tokens, K] (soft
/// or one-hot) to `centres` [K, C], each centre's sum L2-normalised, then the whole: [n, K * C].
pub(crate) fn residual_vlad(x: &Tensor, assignment: &Tensor, centres: &Tensor) -> candle_core::Result<Tensor> {
    let (n, _, channels) = x.dims3()?;
    let k = centres.dim(0)?;
    let weighted = assignment.transpose(1, 2)?.contiguous()?.matmul(x)?;
    let mass = assignment.sum(1)?.unsqueeze(2)?;
    let residuals = weighted.broadcast_sub(&mass.broadcast_mul(&centres.unsqueeze(0)?)?)?;
    unit_rows(&unit_rows(&residuals)?.reshape((n, k * channels))?)
}

/// NetVLAD's soft assignment of unit features `x` [n, tokens, C] to K clusters, softmax(w·x + b)
/// with `weight` [K, C] and `bias` [K]: [n, tokens, K].
pub(crate) fn soft_assignment(x: &Tensor, weight: &Tensor, bias: &Tensor) -> candle_core::Result<Tensor> {
    let (n, tokens, channels) = x.dims3()?;
    let k = bias.dim(0)?;
    let logits = x.reshape((n * tokens, channels))?.matmul(&weight.t()?)?.broadcast_add(&bias.unsqueeze(0)?)?;
    candle_nn::ops::softmax(&logits, D::Minus1)?.reshape((n, tokens, k))
}

impl Model for NetVladLayer {
    /// Patch features [n, tokens, C] to descriptors [n, K * C].
    fn forward(&self, patches: &Tensor) -> candle_core::Result<Tensor> {
        let x = unit_rows(patches)?;
        let assignment = soft_assignment(&x, self.weight.as_tensor(), self.bias.as_tensor())?;
        residual_vlad(&x, &assignment, self.centres.as_tensor())
    }

    fn trainable(&self) -> Vec<Var> {
        vec![self.centres.clone(), self.weight.clone(), self.bias.clone()]
    }

    fn to_bytes(&self, fitted_with: String) -> anyhow::Result<Vec<u8>> {
        let info = VocabularyInfo { readout: self.readout.clone(), fitted_with };
        NetVlad::to_bytes(
            &Self::values(&self.centres)?,
            &Self::values(&self.weight)?,
            &Self::values(&self.bias)?,
            &info,
        )
    }

    fn load(&self, bytes: &[u8]) -> anyhow::Result<()> {
        let table = NetVlad::from_bytes(bytes)?;
        let shape = self.centres.as_tensor().dims2()?;
        if table.info.readout != self.readout || (table.k, table.dim) != shape {
            anyhow::bail!(
                "the checkpoint is a NetVLAD layer of {} centres of {} dimensions on {}, not {} of {} on {}",
                table.k,
                table.dim,
                table.info.readout,
                shape.0,
                shape.1,
                self.readout
            );
        }
        let restored = Self::from_table(&table, self.centres.device())?;
        self.centres.set(restored.centres.as_tensor())?;
        self.weight.set(restored.weight.as_tensor())?;
        self.bias.set(restored.bias.as_tensor())?;
        Ok(())
    }

    fn name(&self) -> &'static str {
        "netvlad"
    }

    /// Patch features of the readout the layer was started on.
    fn check_data(&self, data: &TrainingData) -> anyhow::Result<()> {
        data.ensure_features_of(&self.readout, Some(self.centres.as_tensor().dim(1)?), "the initial NetVLAD layer")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::encoder::vlad::{TableHash, Vocabulary};
    use crate::rng::Rng;
    use crate::train::loss::{triplet_loss, window_distances};

    fn draw(rng: &mut Rng, n: usize) -> Vec<f32> {
        (0..n).map(|_| rng.next_f64() as f32 - 0.5).collect()
    }

    fn layer(k: usize, dim: usize, alpha: f32, seed: u64) -> NetVlad {
        let mut rng = Rng::new(seed);
        let mut centres = draw(&mut rng, k * dim);
        centres.chunks_exact_mut(dim).for_each(crate::encoder::vlad::normalise);
        let info = VocabularyInfo { readout: "test".into(), fitted_with: String::new() };
        let vocab = Vocabulary { k, dim, centres, info, hash: TableHash(0) };
        NetVlad::from_vocabulary(&vocab, alpha, String::new()).unwrap()
    }

    #[test]
    fn the_layer_computes_what_the_encoder_applies_before_and_after_a_save() {
        let dev = Device::Cpu;
        let (k, dim, tokens) = (5, 8, 7);
        let table = layer(k, dim, 3.0, 1);
        let model = NetVladLayer::from_table(&table, &dev).unwrap();
        let mut rng = Rng::new(2);
        // Move every variable away from the start, as training does.
        for var in model.trainable() {
            let noise = Tensor::from_vec(draw(&mut rng, var.elem_count()), var.shape(), &dev).unwrap();
            var.set(&(var.as_tensor() + noise).unwrap()).unwrap();
        }
        let patches = draw(&mut rng, 3 * tokens * dim);
        let here = model.forward(&Tensor::from_slice(&patches, (3, tokens, dim), &dev).unwrap()).unwrap();
        let saved = NetVlad::from_bytes(&model.to_bytes("test".into()).unwrap()).unwrap();
        assert_eq!((saved.k, saved.dim, saved.info.readout.as_str()), (k, dim, "test"));
        let applied = saved.aggregate_batch(&patches, 3);
        for (a, b) in here.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().zip(&applied) {
            assert!((a - b).abs() < 1e-5, "{a} against {b}");
        }
        // --resume reads it back into a fresh layer.
        let fresh = NetVladLayer::from_table(&table, &dev).unwrap();
        fresh.load(&model.to_bytes("test".into()).unwrap()).unwrap();
        let again = fresh.forward(&Tensor::from_slice(&patches, (3, tokens, dim), &dev).unwrap()).unwrap();
        assert_eq!(again.to_vec2::<f32>().unwrap(), here.to_vec2::<f32>().unwrap());
        let other = NetVladLayer::from_table(&layer(k + 1, dim, 3.0, 1), &dev).unwrap();
        assert!(fresh.load(&other.to_bytes(String::new()).unwrap()).is_err(), "another shape is refused");
    }

    #[test]
    fn gradients_reach_the_centres_and_the_assignment_and_nothing_frozen() {
        let dev = Device::Cpu;
        let (k, dim, tokens, windows) = (4, 6, 5, 3);
        let model = NetVladLayer::from_table(&layer(k, dim, 2.0, 3), &dev).unwrap();
        let mut rng = Rng::new(4);
        // The frozen backbone's patch features: two queries and three panoramas of three windows.
        let queries = Tensor::from_vec(draw(&mut rng, 2 * tokens * dim), (2, tokens, dim), &dev).unwrap();
        let panoramas =
            Tensor::from_vec(draw(&mut rng, 3 * windows * tokens * dim), (3 * windows, tokens, dim), &dev).unwrap();
        let q = model.forward(&queries).unwrap();
        let y = model.forward(&panoramas).unwrap().reshape((3, windows, k * dim)).unwrap();
        let d = window_distances(&q, &y).unwrap();
        let positive = Tensor::new(&[0u32, 1], &dev).unwrap();
        let negatives = Tensor::new(&[[1u32, 2], [0, 2]], &dev).unwrap();
        let loss = triplet_loss(&d, &positive, &negatives, 10.0).unwrap().mean().unwrap();
        let grads = loss.backward().unwrap();
        for (name, var) in ["centres", "weight", "bias"].iter().zip(model.trainable()) {
            let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("{name} gets no gradient"));
            let norm = g.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(norm > 1e-10, "{name}: gradient norm {norm}");
        }
        for (name, frozen) in [("queries", &queries), ("windows", &panoramas)] {
            assert!(grads.get(frozen).is_none(), "{name} is frozen but got a gradient");
        }
    }
}
