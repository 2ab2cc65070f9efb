//! The trainable linear head (`--trainable head`): y = L2(Wᵀ(x - mean)) on the frozen backbone and
//! aggregator's descriptor x. It is the same table as a PCA-whitening (mean [D], projection [d, D])
//! so a trained head is saved, pinned by hash and applied by the encoder's one code path for
//! linear tables, and it starts as the whitening it is initialised from.

use candle_core::{Device, Tensor, Var};

use super::Model;
use super::data::TrainingData;
use crate::encoder::whiten::{Whitening, WhiteningInfo};

pub struct LinearHead {
    /// The projection, transposed to [D, d] so the forward pass is one contiguous product.
    weight: Var,
    /// [1, D]; frozen: the descriptors are centred as the initial table centred them.
    mean: Tensor,
    /// The encoder id of the descriptors it takes (the table's `input`).
    input: String,
}

impl LinearHead {
    /// A head that starts as `table` (a whitening or an earlier head).
    pub fn from_table(table: &Whitening, device: &Device) -> candle_core::Result<Self> {
        let projection = Tensor::from_slice(&table.projection, (table.out_dim, table.in_dim), device)?;
        Ok(Self {
            weight: Var::from_tensor(&projection.t()?.contiguous()?)?,
            mean: Tensor::from_slice(&table.mean, (1, table.in_dim), device)?,
            input: table.info.input.clone(),
        })
    }

    /// Projects and L2-normalises descriptors [n, D] into [n, d].
    pub fn project(&self, descriptors: &Tensor) -> candle_core::Result<Tensor> {
        let projected = descriptors.broadcast_sub(&self.mean)?.matmul(self.weight.as_tensor())?;
        let norms = (projected.sqr()?.sum_keepdim(1)? + 1e-24)?.sqrt()?;
        projected.broadcast_div(&norms)
    }

    pub fn weight(&self) -> &Var {
        &self.weight
    }
}

impl Model for LinearHead {
    fn forward(&self, descriptors: &Tensor) -> candle_core::Result<Tensor> {
        self.project(descriptors)
    }

    /// The projection only: the mean stays the initial table's.
    fn trainable(&self) -> Vec<Var> {
        vec![self.weight.clone()]
    }

    /// The head as a table file, with `fitted_with` saying how it was trained.
    fn to_bytes(&self, fitted_with: String) -> anyhow::Result<Vec<u8>> {
        let mean = self.mean.flatten_all()?.to_vec1::<f32>()?;
        let projection = self.weight.as_tensor().t()?.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        Whitening::to_bytes(&mean, &projection, &WhiteningInfo { input: self.input.clone(), fitted_with })
    }

    fn load(&self, bytes: &[u8]) -> anyhow::Result<()> {
        let table = Whitening::from_bytes(bytes)?;
        let (in_dim, out_dim) = self.weight.as_tensor().dims2()?;
        let mean = self.mean.flatten_all()?.to_vec1::<f32>()?;
        if table.info.input != self.input || (table.in_dim, table.out_dim) != (in_dim, out_dim) || table.mean != mean {
            anyhow::bail!(
                "the checkpoint maps {} ({}-d) to {} dimensions from another start, not this run's {} ({in_dim}-d) \
                 to {out_dim}: resume with the same --init",
                table.info.input,
                table.in_dim,
                table.out_dim,
                self.input
            );
        }
        let restored = Self::from_table(&table, self.weight.device())?;
        Ok(self.weight.set(restored.weight.as_tensor())?)
    }

    fn name(&self) -> &'static str {
        "head"
    }

    fn check_data(&self, data: &TrainingData) -> anyhow::Result<()> {
        let in_dim = self.weight.as_tensor().dim(0)?;
        if self.input != data.encoder.0 || data.item_shape != [in_dim] {
            anyhow::bail!(
                "the initial table maps {} ({in_dim}-d); the training data is {} ({:?})",
                self.input,
                data.encoder,
                data.item_shape
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;
    use crate::train::loss::{triplet_loss, window_distances};

    #[test]
    fn gradients_reach_the_projection_and_nothing_frozen() {
        let dev = Device::Cpu;
        let mut rng = Rng::new(9);
        let mut draw = |n: usize| (0..n).map(|_| rng.next_f64() as f32 - 0.5).collect::<Vec<f32>>();
        let (dim, out, windows) = (12, 4, 3);
        let info = WhiteningInfo { input: "x".into(), fitted_with: String::new() };
        let table = Whitening::from_bytes(&Whitening::to_bytes(&draw(dim), &draw(out * dim), &info).unwrap()).unwrap();
        let head = LinearHead::from_table(&table, &dev).unwrap();
        // The frozen backbone's outputs: two queries and three panoramas of three windows.
        let queries = Tensor::from_vec(draw(2 * dim), (2, dim), &dev).unwrap();
        let panoramas = Tensor::from_vec(draw(3 * windows * dim), (3 * windows, dim), &dev).unwrap();
        let q = head.project(&queries).unwrap();
        let y = head.project(&panoramas).unwrap().reshape((3, windows, out)).unwrap();
        let d = window_distances(&q, &y).unwrap();
        let positive = Tensor::new(&[0u32, 1], &dev).unwrap();
        let negatives = Tensor::new(&[[1u32, 2], [0, 2]], &dev).unwrap();
        // A wide margin keeps every hinge active, so a zero gradient would be a real failure.
        let loss = triplet_loss(&d, &positive, &negatives, 10.0).unwrap().mean().unwrap();
        let grads = loss.backward().unwrap();
        let g = grads.get(head.weight().as_tensor()).expect("the projection gets a gradient");
        let norm = g.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(norm > 1e-8, "gradient norm {norm}");
        for (name, frozen) in [("mean", &head.mean), ("queries", &queries), ("windows", &panoramas)] {
            assert!(grads.get(frozen).is_none(), "{name} is frozen but got a gradient");
        }
        assert_eq!(head.trainable().len(), 1, "only the projection is handed to the optimiser");
    }

    #[test]
    fn a_saved_and_loaded_head_gives_the_same_descriptors() {
        let mut rng = Rng::new(5);
        let (dim, out) = (24, 6);
        let mut draw = |n: usize| (0..n).map(|_| rng.next_f64() as f32 - 0.5).collect::<Vec<f32>>();
        let info = WhiteningInfo { input: "x".into(), fitted_with: String::new() };
        let table = Whitening::from_bytes(&Whitening::to_bytes(&draw(dim), &draw(out * dim), &info).unwrap()).unwrap();
        let head = LinearHead::from_table(&table, &Device::Cpu).unwrap();
        // Move the head away from its start, as training does.
        let moved =
            (head.weight().as_tensor() + Tensor::from_vec(draw(dim * out), (dim, out), &Device::Cpu).unwrap()).unwrap();
        head.weight().set(&moved).unwrap();
        let rows = draw(5 * dim);
        let here = head.project(&Tensor::from_slice(&rows, (5, dim), &Device::Cpu).unwrap()).unwrap();
        let saved = Whitening::from_bytes(&head.to_bytes("test".into()).unwrap()).unwrap();
        assert_eq!(saved.info.input, "x");
        let loaded = saved.apply(&rows);
        for (a, b) in here.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().zip(&loaded) {
            assert!((a - b).abs() < 1e-5, "{a} against {b}");
        }
        let reloaded = LinearHead::from_table(&saved, &Device::Cpu).unwrap();
        let again = reloaded.project(&Tensor::from_slice(&rows, (5, dim), &Device::Cpu).unwrap()).unwrap();
        assert_eq!(again.to_vec2::<f32>().unwrap(), here.to_vec2::<f32>().unwrap());
        // --resume loads it into a head that started from the same table, and refuses another start.
        let resumed = LinearHead::from_table(&table, &Device::Cpu).unwrap();
        resumed.load(&head.to_bytes("test".into()).unwrap()).unwrap();
        let again = resumed.project(&Tensor::from_slice(&rows, (5, dim), &Device::Cpu).unwrap()).unwrap();
        assert_eq!(again.to_vec2::<f32>().unwrap(), here.to_vec2::<f32>().unwrap());
        let other = Whitening::from_bytes(&Whitening::to_bytes(&draw(dim), &draw(out * dim), &info).unwrap()).unwrap();
        assert!(
            LinearHead::from_table(&other, &Device::Cpu).unwrap().load(&head.to_bytes(String::new()).unwrap()).is_err()
        );
    }
}
