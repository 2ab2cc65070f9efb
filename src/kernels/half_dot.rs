//! Dot products of f16 rows (little-endian bytes, as segments store them) with f32 queries. The
//! conversion is the cost: `half`'s portable one made brute force over f16 rows 12x slower than
//! over f32, so where the CPU has F16C the rows are converted eight values an instruction.

use half::f16;

use super::dispatch::{Isa, selected};

/// `Σ row[i] query[i]`, `row` holding f16 values as little-endian byte pairs.
pub(crate) fn dot_f16(row: &[u8], query: &[f32]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if selected() != Isa::Baseline && std::arch::is_x86_feature_detected!("f16c") {
        // SAFETY: the CPU has AVX2, FMA (a non-baseline set was selected) and F16C.
        return unsafe { dot_f16c(row, query) };
    }
    portable(row, query)
}

fn portable(row: &[u8], query: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    for (i, (b, q)) in row.chunks_exact(2).zip(query).enumerate() {
        acc[i % 8] += f16::from_le_bytes([b[0], b[1]]).to_f32() * q;
    }
    acc.iter().sum()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,f16c")]
fn dot_f16c(row: &[u8], query: &[f32]) -> f32 {
    use std::arch::x86_64::*;
    let n = (row.len() / 2).min(query.len());
    let (mut acc0, mut acc1) = (_mm256_setzero_ps(), _mm256_setzero_ps());
    let mut i = 0;
    // SAFETY: every load reads [i, i + 16) values, inside both slices since i + 16 <= n.
    unsafe {
        while i + 16 <= n {
            let h0 = _mm_loadu_si128(row.as_ptr().add(2 * i).cast::<__m128i>());
            let h1 = _mm_loadu_si128(row.as_ptr().add(2 * i + 16).cast::<__m128i>());
            acc0 = _mm256_fmadd_ps(_mm256_cvtph_ps(h0), _mm256_loadu_ps(query.as_ptr().add(i)), acc0);
            acc1 = _mm256_fmadd_ps(_mm256_cvtph_ps(h1), _mm256_loadu_ps(query.as_ptr().add(i + 8)), acc1);
            i += 16;
        }
    }
    let mut lanes = [0f32; 8];
    // SAFETY: `lanes` holds eight f32.
    unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), _mm256_add_ps(acc0, acc1)) };
    lanes.iter().sum::<f32>() + portable(&row[2 * i..2 * n], &query[i..n])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::dispatch::with_isa;

    #[test]
    fn the_f16_dot_matches_its_definition_on_every_instruction_set() {
        for len in [1, 7, 16, 17, 40, 512] {
            let values: Vec<f16> = (0..len).map(|i| f16::from_f32(((i * 37 % 101) as f32 - 50.0) / 64.0)).collect();
            let row: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
            let query: Vec<f32> = (0..len).map(|i| ((i * 13 % 29) as f32 - 14.0) / 16.0).collect();
            let slow: f64 = values.iter().zip(&query).map(|(v, q)| f64::from(v.to_f32()) * f64::from(*q)).sum();
            for isa in Isa::available() {
                let fast = f64::from(with_isa(isa, || dot_f16(&row, &query)));
                assert!((fast - slow).abs() < 1e-4 * slow.abs().max(1.0), "len {len}, {isa:?}: {fast} vs {slow}");
            }
        }
    }
}
