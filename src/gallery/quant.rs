//! Int8 scalar quantisation with a per-dimension scale: the compact codes a segment's graph keeps
//! for its distance work, so it holds no second full-precision copy of the rows (a quarter of the
//! bytes of f32). The exact re-score still reads the segment's own f32/f16 rows.
//!
//! Value `v` of dimension `d` is stored as `round(v / scale[d])` in -127..=127, with `scale[d]` the
//! largest |v| seen in that dimension over the segment divided by 127: dimensions of very different
//! spread (as PCA-whitened ones are) each keep their full 8 bits.

use std::fs;
use std::path::Path;
use std::sync::{Arc, OnceLock};

use anyhow::{Context, ensure};
use hnsw_rs::prelude::Distance;

use crate::kernels::dispatched;

const MAGIC: &[u8; 8] = b"PANOQ8\0\0";

/// The per-dimension scales of one segment's codes.
#[derive(Debug, Clone, PartialEq)]
pub struct Quantizer {
    scale: Vec<f32>,
}

impl Quantizer {
    /// Fits the scales to `rows` (all of one length).
    pub fn fit(rows: &[&[f32]]) -> anyhow::Result<Self> {
        let dim = rows.first().map(|r| r.len()).context("cannot fit a quantiser to no rows")?;
        let mut max_abs = vec![0f32; dim];
        for row in rows {
            ensure!(row.len() == dim, "row has {} values, expected {dim}", row.len());
            for (m, v) in max_abs.iter_mut().zip(*row) {
                *m = m.max(v.abs());
            }
        }
        // A dimension that is zero everywhere still needs a scale that divides.
        Ok(Self { scale: max_abs.into_iter().map(|m| if m > 0.0 { m / 127.0 } else { 1.0 }).collect() })
    }

    /// Scales read back from a graph file; each must be finite and positive.
    pub fn from_scales(scale: Vec<f32>) -> anyhow::Result<Self> {
        ensure!(!scale.is_empty() && scale.iter().all(|s| s.is_finite() && *s > 0.0), "a bad quantiser scale");
        Ok(Self { scale })
    }

    pub fn dim(&self) -> usize {
        self.scale.len()
    }

    pub fn scales(&self) -> &[f32] {
        &self.scale
    }

    /// `query` times the scales: its dot with a row's codes ([`code_dot`]) is the dot with the
    /// decoded row, the query itself not quantised.
    pub fn weighted_query(&self, query: &[f32]) -> Vec<f32> {
        query.iter().zip(&self.scale).map(|(q, s)| q * s).collect()
    }

    /// The codes of `v`; values beyond the fitted range (a query's) saturate.
    pub fn encode(&self, v: &[f32]) -> Vec<i8> {
        debug_assert_eq!(v.len(), self.dim());
        v.iter().zip(&self.scale).map(|(x, s)| (x / s).round().clamp(-127.0, 127.0) as i8).collect()
    }

    /// The graph distance over these codes: `1 - dot`, the dot taken on the decoded values.
    pub fn distance(&self) -> QuantDot {
        let dist = QuantDot::default();
        dist.bind(self).expect("a new distance is unbound");
        dist
    }

    fn weights(&self) -> Vec<f32> {
        self.scale.iter().map(|s| s * s).collect()
    }

    /// Writes the scales to `path` (magic, dim as u32, then f32 scales, little endian).
    #[cfg(test)]
    pub fn write(&self, path: &Path) -> anyhow::Result<()> {
        use std::io::Write;
        let mut out = fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
        let mut bytes = Vec::with_capacity(12 + 4 * self.dim());
        bytes.extend_from_slice(MAGIC);
        bytes.extend_from_slice(&(self.dim() as u32).to_le_bytes());
        self.scale.iter().for_each(|s| bytes.extend_from_slice(&s.to_le_bytes()));
        out.write_all(&bytes)?;
        out.sync_all()?;
        Ok(())
    }

    pub fn read(path: &Path) -> anyhow::Result<Self> {
        let bytes = fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        ensure!(bytes.len() >= 12 && &bytes[..8] == MAGIC, "{} is not a quantiser file", path.display());
        let dim = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes")) as usize;
        ensure!(bytes.len() == 12 + 4 * dim, "{} is {} bytes, its dim {dim} implies more", path.display(), bytes.len());
        let scale: Vec<f32> =
            bytes[12..].chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes"))).collect();
        ensure!(scale.iter().all(|s| s.is_finite() && *s > 0.0), "{} holds a bad scale", path.display());
        Ok(Self { scale })
    }
}

/// `1 - Σ w[d] a[d] b[d]` over int8 codes, `w` the squared scales; clamped at 0 (hnsw_rs expects
/// no negative distance, and quantisation can push a self-match's dot past 1).
///
/// hnsw_rs maps a dump's vectors only when it builds the distance itself (`Default`), so a
/// reloaded graph's distance starts unbound and is bound to the segment's scales right after.
#[derive(Debug, Clone, Default)]
pub struct QuantDot {
    weights: Arc<OnceLock<Vec<f32>>>,
}

impl QuantDot {
    /// Gives an unbound distance its scales; an error if it already has some.
    pub fn bind(&self, quantizer: &Quantizer) -> anyhow::Result<()> {
        self.weights.set(quantizer.weights()).map_err(|_| anyhow::anyhow!("the graph distance is already bound"))
    }
}

impl Distance<i8> for QuantDot {
    fn eval(&self, a: &[i8], b: &[i8]) -> f32 {
        let weights = self.weights.get().expect("the graph distance is bound to its scales before use");
        (1.0 - weighted_dot(weights, a, b)).max(0.0)
    }
}

dispatched! {
    /// `Σ w[d] a[d] b[d]` over sixteen independent partial sums, so the compiler vectorises it
    /// (the graph build's hot loop: every distance it takes).
    fn weighted_dot(w: &[f32], a: &[i8], b: &[i8]) -> f32 {
        const LANES: usize = 16;
        let n = w.len().min(a.len()).min(b.len());
        let (w, a, b) = (&w[..n], &a[..n], &b[..n]);
        let mut acc = [0f32; LANES];
        let (wc, ac, bc) = (w.chunks_exact(LANES), a.chunks_exact(LANES), b.chunks_exact(LANES));
        let tail: f32 = wc
            .remainder()
            .iter()
            .zip(ac.remainder())
            .zip(bc.remainder())
            .map(|((w, a), b)| w * f32::from(*a) * f32::from(*b))
            .sum();
        for ((w, a), b) in wc.zip(ac).zip(bc) {
            for k in 0..LANES {
                acc[k] += w[k] * (f32::from(a[k]) * f32::from(b[k]));
            }
        }
        acc.iter().sum::<f32>() + tail
    }
}

dispatched! {
    /// `Σ w[d] c[d]`: a weighted query against one row's codes, over sixteen partial sums.
    pub fn code_dot(w: &[f32], c: &[i8]) -> f32 {
        const LANES: usize = 16;
        let n = w.len().min(c.len());
        let (w, c) = (&w[..n], &c[..n]);
        let mut acc = [0f32; LANES];
        let (wc, cc) = (w.chunks_exact(LANES), c.chunks_exact(LANES));
        let tail: f32 = wc.remainder().iter().zip(cc.remainder()).map(|(w, c)| w * f32::from(*c)).sum();
        for (w, c) in wc.zip(cc) {
            for k in 0..LANES {
                acc[k] += w[k] * f32::from(c[k]);
            }
        }
        acc.iter().sum::<f32>() + tail
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::dispatch::{Isa, with_isa};

    #[test]
    fn codes_decode_close_to_the_values_and_the_distance_follows_the_dot() {
        let rows: Vec<Vec<f32>> =
            (0..50).map(|i| (0..40).map(|d| ((i * 7 + d * 13) % 17) as f32 / 17.0 - 0.5).collect()).collect();
        let refs: Vec<&[f32]> = rows.iter().map(Vec::as_slice).collect();
        let q = Quantizer::fit(&refs).unwrap();
        let dist = q.distance();
        for (a, b) in rows.iter().zip(rows.iter().skip(1)) {
            let exact: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
            let approx = 1.0 - dist.eval(&q.encode(a), &q.encode(b));
            // Each code is within half a step (max/254) of its value.
            assert!((exact - approx).abs() < 0.05 * exact.abs().max(1.0), "{exact} vs {approx}");
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("q");
        q.write(&path).unwrap();
        assert_eq!(Quantizer::read(&path).unwrap(), q);
        fs::write(&path, b"PANOQ8\0\0\x05\0\0\0").unwrap();
        assert!(Quantizer::read(&path).is_err());
    }

    #[test]
    fn the_dot_matches_its_definition_on_every_instruction_set() {
        for len in [1, 16, 37, 512] {
            let w: Vec<f32> = (0..len).map(|i| 0.01 * (i as f32 + 1.0)).collect();
            let a: Vec<i8> = (0..len).map(|i| (i * 11 % 255) as u8 as i8).collect();
            let b: Vec<i8> = (0..len).map(|i| (i * 5 % 200) as i8).collect();
            let slow: f64 = (0..len).map(|i| f64::from(w[i]) * f64::from(a[i]) * f64::from(b[i])).sum();
            for isa in Isa::available() {
                let fast = f64::from(with_isa(isa, || weighted_dot(&w, &a, &b)));
                assert!((fast - slow).abs() < 1e-4 * slow.abs().max(1.0), "len {len}, {isa:?}: {fast} vs {slow}");
                let asymmetric: f64 = (0..len).map(|i| f64::from(w[i]) * f64::from(a[i])).sum();
                let fast = f64::from(with_isa(isa, || code_dot(&w, &a)));
                assert!((fast - asymmetric).abs() < 1e-4 * asymmetric.abs().max(1.0), "code_dot, len {len}, {isa:?}");
            }
        }
    }
}
