//! Aggregators: from backbone features to one L2-normalised descriptor per image.

use anyhow::bail;
use candle_core::{D, Tensor};
use rayon::prelude::*;

use super::Features;
use super::vlad::TableHash;

/// Clamp floor before GeM's power, so negative activations (ViT tokens) cannot produce NaN.
pub const GEM_EPS: f32 = 1e-6;

/// How a backbone's features become a global descriptor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Aggregator {
    /// Global average pooling over positions (GAP).
    Mean,
    /// Generalised mean pooling with exponent `p` (3 by default; learnable in training).
    Gem { p: f32 },
    /// The transformer's class token.
    Cls,
    /// The class token and GeM over the patch tokens, each normalised, concatenated.
    ClsGem { p: f32 },
    /// VLAD over the patch features with the `k`-centre vocabulary of hash `vocab` (see
    /// [`super::vlad`]); the encoder holds the vocabulary, so [`Aggregator::apply`] refuses it.
    Vlad { k: usize, vocab: TableHash },
    /// NetVLAD's soft assignment over `k` centres, the trained layer of hash `layer` (see
    /// [`super::netvlad`]); like VLAD, the encoder holds the table.
    NetVlad { k: usize, layer: TableHash },
}

impl Aggregator {
    pub const DEFAULT_GEM_P: f32 = 3.0;

    pub fn parse(name: &str) -> anyhow::Result<Self> {
        Ok(match name {
            "mean" | "gap" => Self::Mean,
            "gem" => Self::Gem { p: Self::DEFAULT_GEM_P },
            "cls" => Self::Cls,
            "cls+gem" => Self::ClsGem { p: Self::DEFAULT_GEM_P },
            other => {
                // `gem2.5` and `cls+gem2.5` name a non-default exponent, as `id()` writes them.
                let exponent = |rest: &str| rest.parse::<f32>().ok().filter(|p| p.is_finite() && *p > 0.0);
                if let Some(p) = other.strip_prefix("cls+gem").and_then(exponent) {
                    Self::ClsGem { p }
                } else if let Some(p) = other.strip_prefix("gem").and_then(exponent) {
                    Self::Gem { p }
                } else if let Some((k, hash)) = other.strip_prefix("netvlad").and_then(|rest| rest.split_once('-')) {
                    Self::NetVlad { k: centre_count(k, "netvlad")?, layer: TableHash::parse(hash)? }
                } else if let Some((k, hash)) = other.strip_prefix("vlad").and_then(|rest| rest.split_once('-')) {
                    Self::Vlad { k: centre_count(k, "vlad")?, vocab: TableHash::parse(hash)? }
                } else {
                    bail!("unknown aggregator {other:?}; use mean, gem, cls, cls+gem, vlad or netvladK-HASH")
                }
            }
        })
    }

    /// The name used in descriptor ids; GeM names a non-default exponent.
    pub fn id(&self) -> String {
        let gem = |p: f32| if p == Self::DEFAULT_GEM_P { String::new() } else { format!("{p}") };
        match *self {
            Self::Mean => "mean".into(),
            Self::Gem { p } => format!("gem{}", gem(p)),
            Self::Cls => "cls".into(),
            Self::ClsGem { p } => format!("cls+gem{}", gem(p)),
            Self::Vlad { k, vocab } => format!("vlad{k}-{vocab}"),
            Self::NetVlad { k, layer } => format!("netvlad{k}-{layer}"),
        }
    }

    /// The descriptor length for a backbone of `channels` features.
    pub fn dim(&self, channels: usize) -> usize {
        match self {
            Self::ClsGem { .. } => 2 * channels,
            Self::Vlad { k, .. } | Self::NetVlad { k, .. } => k * channels,
            _ => channels,
        }
    }

    /// Whether this is VLAD or NetVLAD: patch features of a transformer, through a table.
    pub fn is_vlad(&self) -> bool {
        matches!(self, Self::Vlad { .. } | Self::NetVlad { .. })
    }

    /// Whether this aggregator needs a class token (CNN feature maps have none).
    pub fn needs_cls(&self) -> bool {
        matches!(self, Self::Cls | Self::ClsGem { .. })
    }

    /// Pools `features` into [B, dim] L2-normalised descriptors.
    pub fn apply(&self, features: &Features) -> anyhow::Result<Tensor> {
        let pooled = match (self, features) {
            (Self::Mean, Features::Map(map)) => map.flatten_from(2)?.mean(D::Minus1)?,
            (Self::Gem { p }, Features::Map(map)) => gem(&map.flatten_from(2)?, *p, Axis::Last)?,
            (Self::Mean, Features::Tokens { patches, .. }) => patches.mean(1)?,
            (Self::Gem { p }, Features::Tokens { patches, .. }) => gem(patches, *p, Axis::Middle)?,
            (Self::Cls, Features::Tokens { cls, .. }) => cls.clone(),
            (Self::ClsGem { p }, Features::Tokens { cls, patches, .. }) => {
                Tensor::cat(&[l2_normalise(cls)?, l2_normalise(&gem(patches, *p, Axis::Middle)?)?], 1)?
            }
            (Self::Cls | Self::ClsGem { .. }, Features::Map(_)) => {
                bail!("aggregator {} needs a class token; CNN backbones have none", self.id())
            }
            (Self::Vlad { .. } | Self::NetVlad { .. }, _) => {
                bail!("aggregator {} needs its table: encode through an Encoder", self.id())
            }
        };
        l2_normalise(&pooled)
    }
}

/// The K of `vladK-HASH` or `netvladK-HASH`.
fn centre_count(k: &str, name: &str) -> anyhow::Result<usize> {
    k.parse()
        .ok()
        .filter(|&k| k > 0)
        .ok_or_else(|| anyhow::anyhow!("{name} needs a centre count, e.g. {name}32-1a2b3c4d"))
}

/// Which axis of a [B, X, Y] tensor GeM averages over.
#[derive(Clone, Copy)]
enum Axis {
    /// Patch tokens [B, positions, channels].
    Middle,
    /// Flattened feature maps [B, channels, positions].
    Last,
}

/// GeM, (mean(max(x, eps)^p))^(1/p), over `axis` of a [B, X, Y] tensor, pooled on the CPU in one
/// pass. candle's chain of clamp, powf, strided mean and powf made four passes, the powf scalar:
/// about 1 ms per 224-px ViT crop, a fortieth of the backbone.
fn gem(x: &Tensor, p: f32, axis: Axis) -> candle_core::Result<Tensor> {
    let (batch, rows, cols) = x.dims3()?;
    let values = super::dense::flat(x)?;
    let (positions, channels) = match axis {
        Axis::Middle => (rows, cols),
        Axis::Last => (cols, rows),
    };
    // Integer exponents (the default 3) by multiplication, which vectorises; others by powf.
    let integer = (p.fract() == 0.0 && (1.0..=8.0).contains(&p)).then_some(p as u32);
    let power = |v: f32| {
        let v = v.max(GEM_EPS);
        match integer {
            Some(n) => (1..n).fold(v, |acc, _| acc * v),
            None => v.powf(p),
        }
    };
    let mut pooled = vec![0f32; batch * channels];
    pooled.par_chunks_mut(channels).zip(values.par_chunks(rows * cols)).for_each(|(sums, image)| {
        match axis {
            Axis::Middle => {
                for token in image.chunks_exact(channels) {
                    sums.iter_mut().zip(token).for_each(|(s, &v)| *s += power(v));
                }
            }
            Axis::Last => {
                for (s, channel) in sums.iter_mut().zip(image.chunks_exact(positions)) {
                    *s = channel.iter().map(|&v| power(v)).sum();
                }
            }
        }
        sums.iter_mut().for_each(|s| *s = (*s / positions as f32).powf(1.0 / p));
    });
    Tensor::from_vec(pooled, (batch, channels), x.device())
}

/// Divides each row of a [B, D] tensor by its L2 norm.
pub fn l2_normalise(x: &Tensor) -> anyhow::Result<Tensor> {
    let norm = x.sqr()?.sum_keepdim(D::Minus1)?.sqrt()?.clamp(1e-12, f64::INFINITY)?;
    Ok(x.broadcast_div(&norm)?)
}

#[cfg(test)]
mod tests {
    use candle_core::Device;

    use super::*;

    fn rows(t: &Tensor) -> Vec<Vec<f32>> {
        t.to_vec2().unwrap()
    }

    #[test]
    fn mean_and_gem_on_a_feature_map() {
        // One image, two channels of 2x2: channel 0 constant 2, channel 1 = [1, 2, 3, 4].
        let map = Tensor::new(&[[[[2f32, 2.], [2., 2.]], [[1., 2.], [3., 4.]]]], &Device::Cpu).unwrap();
        let mean = Aggregator::Mean.apply(&Features::Map(map.clone())).unwrap();
        let n = (2f32 * 2. + 2.5 * 2.5).sqrt();
        let got = rows(&mean);
        assert!((got[0][0] - 2. / n).abs() < 1e-6 && (got[0][1] - 2.5 / n).abs() < 1e-6, "{got:?}");

        let gem = Aggregator::Gem { p: 3.0 }.apply(&Features::Map(map)).unwrap();
        let g1 = ((1f32 + 8. + 27. + 64.) / 4.).cbrt();
        let n = (4. + g1 * g1).sqrt();
        let got = rows(&gem);
        assert!((got[0][0] - 2. / n).abs() < 1e-5 && (got[0][1] - g1 / n).abs() < 1e-5, "{got:?}");
    }

    #[test]
    fn gem_matches_its_formula_on_both_axes_and_any_exponent() {
        let x = Tensor::randn(0f32, 1.0, (3, 5, 7), &Device::Cpu).unwrap();
        for p in [1.0, 3.0, 2.5] {
            for (axis, dim) in [(Axis::Middle, 1), (Axis::Last, 2)] {
                let expected = x.clamp(1e-6, f64::INFINITY).unwrap().powf(p as f64).unwrap().mean(dim).unwrap();
                let expected = expected.powf(1.0 / p as f64).unwrap();
                let diff = (gem(&x, p, axis).unwrap() - expected).unwrap().abs().unwrap();
                let worst: f32 = diff.flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap();
                assert!(worst < 1e-5, "p {p}, dim {dim}: max error {worst}");
            }
        }
    }

    #[test]
    fn cls_gem_concatenates_normalised_parts() {
        let cls = Tensor::new(&[[3f32, 4.]], &Device::Cpu).unwrap();
        let patches = Tensor::new(&[[[1f32, 0.], [1., 0.]]], &Device::Cpu).unwrap();
        let features = Features::Tokens { cls, patches, grid: (1, 2) };
        let d = rows(&Aggregator::ClsGem { p: 3.0 }.apply(&features).unwrap());
        let s = std::f32::consts::FRAC_1_SQRT_2;
        let want = [0.6 * s, 0.8 * s, s, 1e-6 * s];
        for (g, w) in d[0].iter().zip(want) {
            assert!((g - w).abs() < 1e-4, "{d:?}");
        }
        assert!(
            Aggregator::Cls
                .apply(&Features::Map(Tensor::zeros((1, 2, 1, 1), candle_core::DType::F32, &Device::Cpu).unwrap()))
                .is_err()
        );
    }

    #[test]
    fn ids_round_trip() {
        for name in ["mean", "gem", "cls", "cls+gem"] {
            assert_eq!(Aggregator::parse(name).unwrap().id(), name);
        }
        assert!(Aggregator::parse("max").is_err());
        let vlad = Aggregator::parse("vlad32-1a2b3c4d").unwrap();
        assert_eq!(vlad, Aggregator::Vlad { k: 32, vocab: TableHash(0x1a2b_3c4d) });
        assert_eq!((vlad.id().as_str(), vlad.dim(384)), ("vlad32-1a2b3c4d", 32 * 384));
        let netvlad = Aggregator::parse("netvlad32-0000abcd").unwrap();
        assert_eq!(netvlad, Aggregator::NetVlad { k: 32, layer: TableHash(0xabcd) });
        assert_eq!((netvlad.id().as_str(), netvlad.dim(384)), ("netvlad32-0000abcd", 32 * 384));
        assert!(netvlad.is_vlad() && vlad.is_vlad() && !Aggregator::Mean.is_vlad());
        for bad in
            ["vlad", "vlad32", "vlad0-1a2b3c4d", "vlad32-1a2b", "vladx-1a2b3c4d", "netvlad32", "netvlad-1a2b3c4d"]
        {
            assert!(Aggregator::parse(bad).is_err(), "{bad}");
        }
    }
}
