//! The trainable GeM exponent (`--trainable gem`): generalised-mean pooling, (mean(max(x, ε)^p))^(1/p),
//! over the frozen backbone's patch tokens or feature-map positions, with p as the one variable
//! (Radenović et al. 2018 learn it the same way). It is saved as a small table holding p; the
//! encoder id then names the exponent itself (`gem2.81`), so no hash is needed to tell two apart.

use candle_core::{D, Device, Tensor, Var};

use super::Model;
use super::data::TrainingData;
use crate::encoder::aggregate::GEM_EPS;
use crate::encoder::trained::GemExponent;
use crate::encoder::vlad::VocabularyInfo;

pub struct GemLayer {
    /// [1]: the exponent.
    p: Var,
    /// The readout it pools (the table's metadata).
    readout: String,
}

impl GemLayer {
    pub fn new(p: f32, readout: String, device: &Device) -> candle_core::Result<Self> {
        Ok(Self { p: Var::from_tensor(&Tensor::new(&[p], device)?)?, readout })
    }

    pub fn p(&self) -> candle_core::Result<f32> {
        self.p.as_tensor().to_vec1::<f32>().map(|v| v[0])
    }
}

impl Model for GemLayer {
    /// Features [n, positions, channels] to descriptors [n, channels]. x^p as exp(p ln x), so the
    /// exponent gets a gradient.
    fn forward(&self, features: &Tensor) -> candle_core::Result<Tensor> {
        let p = self.p.as_tensor();
        let powered = features.maximum(GEM_EPS)?.log()?.broadcast_mul(p)?.exp()?;
        let pooled = powered.mean(1)?.log()?.broadcast_div(p)?.exp()?;
        pooled.broadcast_div(&(pooled.sqr()?.sum_keepdim(D::Minus1)? + 1e-24)?.sqrt()?)
    }

    fn trainable(&self) -> Vec<Var> {
        vec![self.p.clone()]
    }

    fn to_bytes(&self, fitted_with: String) -> anyhow::Result<Vec<u8>> {
        GemExponent { p: self.p()?, info: VocabularyInfo { readout: self.readout.clone(), fitted_with } }.to_bytes()
    }

    fn load(&self, bytes: &[u8]) -> anyhow::Result<()> {
        let table = GemExponent::from_bytes(bytes)?;
        if table.info.readout != self.readout {
            anyhow::bail!("the checkpoint is a GeM exponent on {}, not on {}", table.info.readout, self.readout);
        }
        Ok(self.p.set(&Tensor::new(&[table.p], self.p.device())?)?)
    }

    fn name(&self) -> &'static str {
        "gem"
    }

    fn check_data(&self, data: &TrainingData) -> anyhow::Result<()> {
        data.ensure_features_of(&self.readout, None, "GeM")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::encoder::{Aggregator, Features};
    use crate::rng::Rng;

    #[test]
    fn the_layer_pools_as_the_encoder_does_and_its_exponent_learns() {
        let dev = Device::Cpu;
        let mut rng = Rng::new(8);
        let (n, positions, channels) = (3, 5, 4);
        // ViT tokens can be negative: both clamp them at GeM's floor.
        let values: Vec<f32> = (0..n * positions * channels).map(|_| rng.next_f64() as f32 * 2.0 - 0.3).collect();
        let patches = Tensor::from_vec(values, (n, positions, channels), &dev).unwrap();
        let layer = GemLayer::new(2.5, "test".into(), &dev).unwrap();
        let ours = layer.forward(&patches).unwrap().to_vec2::<f32>().unwrap();
        let features = Features::Tokens {
            cls: Tensor::zeros((n, channels), candle_core::DType::F32, &dev).unwrap(),
            patches: patches.clone(),
            grid: (1, positions),
        };
        let encoder = Aggregator::Gem { p: 2.5 }.apply(&features).unwrap().to_vec2::<f32>().unwrap();
        for (a, b) in ours.iter().flatten().zip(encoder.iter().flatten()) {
            assert!((a - b).abs() < 1e-5, "{ours:?} against {encoder:?}");
        }
        let loss = layer.forward(&patches).unwrap().narrow(1, 0, 1).unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let g = grads.get(layer.p.as_tensor()).expect("p gets a gradient").to_vec1::<f32>().unwrap();
        assert!(g[0].abs() > 1e-6, "{g:?}");
        assert!(grads.get(&patches).is_none(), "the features are frozen");
        // Saved and loaded, the exponent is the same; another readout is refused.
        layer.p.set(&Tensor::new(&[3.25f32], &dev).unwrap()).unwrap();
        let bytes = layer.to_bytes("test".into()).unwrap();
        let fresh = GemLayer::new(3.0, "test".into(), &dev).unwrap();
        fresh.load(&bytes).unwrap();
        assert_eq!(fresh.p().unwrap(), 3.25);
        assert!(GemLayer::new(3.0, "other".into(), &dev).unwrap().load(&bytes).is_err());
    }
}
