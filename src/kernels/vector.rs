//! Element-wise and row-wise f32 kernels for the transformer: LayerNorm, exact (erf) GELU and
//! softmax, working in place on slices so a forward pass allocates nothing per op. Each is
//! [`dispatched!`]: the loops are written so LLVM vectorises them, with no branches and reductions
//! over 16 independent lanes (a plain `sum()` over f32 stays scalar, since float addition is not
//! associative).

use super::dispatched;

/// Lanes of the reductions: one AVX-512 register of f32.
const LANES: usize = 16;

/// Sum over `LANES` independent accumulators, then across them.
#[inline(always)]
fn lane_sum(values: &[f32], mut term: impl FnMut(f32) -> f32) -> f32 {
    let mut lanes = [0f32; LANES];
    let chunks = values.chunks_exact(LANES);
    let tail: f32 = chunks.remainder().iter().map(|&v| term(v)).sum();
    for chunk in chunks {
        for (lane, &v) in lanes.iter_mut().zip(chunk) {
            *lane += term(v);
        }
    }
    lanes.iter().sum::<f32>() + tail
}

#[inline(always)]
fn lane_max(values: &[f32]) -> f32 {
    let mut lanes = [f32::NEG_INFINITY; LANES];
    let chunks = values.chunks_exact(LANES);
    let tail = chunks.remainder().iter().copied().fold(f32::NEG_INFINITY, f32::max);
    for chunk in chunks {
        for (lane, &v) in lanes.iter_mut().zip(chunk) {
            // Not `f32::max`, whose NaN handling costs a compare and a blend per vector.
            *lane = if v > *lane { v } else { *lane };
        }
    }
    lanes.into_iter().fold(tail, f32::max)
}

dispatched! {
    /// `out = (x - mean(x)) / sqrt(var(x) + eps) * weight + bias`, for one row.
    pub(crate) fn layer_norm(x: &[f32], out: &mut [f32], weight: &[f32], bias: &[f32], eps: f32) {
        let n = x.len() as f32;
        let mean = lane_sum(x, |v| v) / n;
        let var = lane_sum(x, |v| (v - mean) * (v - mean)) / n;
        let inv_std = 1.0 / (var + eps).sqrt();
        for (((o, &v), &w), &b) in out.iter_mut().zip(x).zip(weight).zip(bias) {
            *o = (v - mean) * inv_std * w + b;
        }
    }
}

dispatched! {
    /// `x = x * (1 + erf(x / sqrt 2)) / 2` in place: the exact GELU DINOv2 was trained with.
    pub(crate) fn gelu_erf(values: &mut [f32]) {
        for v in values.iter_mut() {
            *v = 0.5 * *v * (1.0 + erf(*v * std::f32::consts::FRAC_1_SQRT_2));
        }
    }
}

dispatched! {
    /// `x = exp(x - max x) / sum exp(x - max x)` in place, for one row.
    pub(crate) fn softmax(values: &mut [f32]) {
        let max = lane_max(values);
        for v in values.iter_mut() {
            *v = exp(*v - max);
        }
        let inv_sum = 1.0 / lane_sum(values, |v| v);
        for v in values.iter_mut() {
            *v *= inv_sum;
        }
    }
}

/// erf as a rational function of degree 13/8 on [-4, 4] (beyond, erf is ±1 in f32), the form of
/// Eigen's `generic_fast_erf_float`: branch-free, so it vectorises. Max error about 1e-7.
#[inline(always)]
pub(crate) fn erf(x: f32) -> f32 {
    let x = x.clamp(-4.0, 4.0);
    let x2 = x * x;
    let mut p = x2 * -2.726_142_3e-10 + 2.770_681_4e-8;
    for c in [-2.101_024e-6, -5.692_506_4e-5, -7.349_906e-4, -2.954_600_1e-3, -1.609_603_3e-2] {
        p = x2 * p + c;
    }
    let mut q = x2 * -1.456_607_2e-5 - 2.133_740_6e-4;
    for c in [-1.682_827e-3, -7.373_329e-3, -1.426_474e-2] {
        q = x2 * q + c;
    }
    x * p / q
}

/// e^x by Cody-Waite range reduction and Cephes' degree-6 polynomial, with the power of two
/// built in the exponent bits. Inputs below -87 give about 1e-38 instead of 0, which a softmax
/// over at least one finite score cannot tell apart.
#[inline(always)]
pub(crate) fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    let n = (x * std::f32::consts::LOG2_E + 0.5).floor();
    let r = x - n * 0.693_359_4 + n * 2.121_944_4e-4;
    let mut p = 1.987_569_1e-4;
    for c in [1.398_199_9e-3, 8.333_452e-3, 4.166_579_6e-2, 0.166_666_65, 0.5] {
        p = p * r + c;
    }
    let y = p * r * r + r + 1.0;
    // 2^n from its biased exponent n + 127 in 1..=254. Adding 2^23 puts that integer in the low
    // mantissa bits; unlike `as i32`, which LLVM does lane by lane, this stays in vector registers.
    let biased = (n + (127.0 + 8_388_608.0)).to_bits() & 0x7f_ffff;
    y * f32::from_bits(biased << 23)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::dispatch::{Isa, with_isa};

    fn grid(from: f32, to: f32, steps: usize) -> impl Iterator<Item = f32> {
        (0..=steps).map(move |i| from + (to - from) * i as f32 / steps as f32)
    }

    #[test]
    fn erf_matches_a_double_precision_reference() {
        let worst = grid(-6.0, 6.0, 100_000)
            .map(|x| (f64::from(erf(x)) - candle_core::cpu::erf::erf_f64(f64::from(x))).abs())
            .fold(0.0, f64::max);
        assert!(worst < 5e-7, "max erf error {worst}");
    }

    #[test]
    fn exp_has_a_relative_error_of_a_few_ulps() {
        let worst =
            grid(-80.0, 80.0, 100_000).map(|x| ((exp(x) as f64) / (x as f64).exp() - 1.0).abs()).fold(0.0, f64::max);
        assert!(worst < 1e-6, "max relative exp error {worst}");
        assert!(exp(-1e30) < 1e-37 && exp(f32::NEG_INFINITY) < 1e-37);
    }

    #[test]
    fn kernels_match_their_definitions_for_rows_of_any_length_on_every_instruction_set() {
        for isa in Isa::available() {
            with_isa(isa, || kernels_match_their_definitions(isa));
        }
    }

    fn kernels_match_their_definitions(isa: Isa) {
        for len in [1, 7, 16, 31, 257, 384] {
            let x: Vec<f32> = (0..len).map(|i| ((i * 37 % 101) as f32 - 50.0) / 7.0).collect();

            let mut soft = x.clone();
            softmax(&mut soft);
            let max = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let total: f64 = x.iter().map(|&v| f64::from(v - max).exp()).sum();
            for (&s, &v) in soft.iter().zip(&x) {
                assert!((f64::from(s) - f64::from(v - max).exp() / total).abs() < 1e-6, "softmax, len {len}, {isa:?}");
            }

            let (weight, bias): (Vec<f32>, Vec<f32>) = (0..len).map(|i| (1.0 + i as f32 / 10.0, i as f32)).unzip();
            let mut normed = vec![0.0; len];
            layer_norm(&x, &mut normed, &weight, &bias, 1e-6);
            let mean = x.iter().map(|&v| f64::from(v)).sum::<f64>() / len as f64;
            let var = x.iter().map(|&v| (f64::from(v) - mean).powi(2)).sum::<f64>() / len as f64;
            for i in 0..len {
                let expected =
                    (f64::from(x[i]) - mean) / (var + 1e-6).sqrt() * f64::from(weight[i]) + f64::from(bias[i]);
                assert!(
                    (f64::from(normed[i]) - expected).abs() < 1e-4 * expected.abs().max(1.0),
                    "layer norm, len {len}, {isa:?}"
                );
            }

            let mut gelu = x.clone();
            gelu_erf(&mut gelu);
            for (&g, &v) in gelu.iter().zip(&x) {
                let v = f64::from(v);
                let expected = 0.5 * v * (1.0 + candle_core::cpu::erf::erf_f64(v / std::f64::consts::SQRT_2));
                assert!((f64::from(g) - expected).abs() < 1e-5 * expected.abs().max(1.0), "gelu, len {len}, {isa:?}");
            }
        }
    }
}
