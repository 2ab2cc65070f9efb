//! PCA-whitening of descriptors: a pinned table (mean [D], projection [d, D]) fitted on training
//! windows' descriptors, applied after the aggregator and followed by L2 normalisation. It is named
//! in the encoder id by its hash (`+pca512-1a2b3c4d`), as VLAD vocabularies are. A linear head
//! trained by `panoloc train` is the same table under another kind (`+head512-1a2b3c4d`).
//!
//! The fit works on the n x n Gram matrix of the centred samples (n is far below D for VLAD) and
//! diagonalises it with nalgebra.

use std::path::Path;
use std::sync::Arc;

use anyhow::{Context, bail};
use rayon::prelude::*;
use safetensors::{Dtype, tensor::TensorView};
use serde::{Deserialize, Serialize};

use super::ProjectionKind;
use super::vlad::{TableHash, builtin_table, install_bytes, normalise, read_f32, read_info, resolve_bytes};

/// The whitenings that ship with panoloc, compiled in.
const BUILTIN_WHITENINGS: &[&[u8]] = &[];

/// Whether the table of this kind and hash is compiled in.
pub(crate) fn is_builtin(kind: ProjectionKind, hash: TableHash) -> bool {
    kind == ProjectionKind::Pca && builtin_table(BUILTIN_WHITENINGS, hash).is_some()
}

/// What a whitening was fitted on.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct WhiteningInfo {
    /// The encoder id of the descriptors it takes.
    pub input: String,
    pub fitted_with: String,
}

#[derive(Debug, Clone)]
pub struct Whitening {
    pub in_dim: usize,
    pub out_dim: usize,
    pub mean: Vec<f32>,
    /// [out_dim * in_dim], row-major.
    pub projection: Vec<f32>,
    pub info: WhiteningInfo,
    pub hash: TableHash,
}

impl Whitening {
    pub fn to_bytes(mean: &[f32], projection: &[f32], info: &WhiteningInfo) -> anyhow::Result<Vec<u8>> {
        let bytes = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let (m, p) = (bytes(mean), bytes(projection));
        let out = projection.len() / mean.len();
        let tensors = [
            ("mean", TensorView::new(Dtype::F32, vec![mean.len()], &m)?),
            ("projection", TensorView::new(Dtype::F32, vec![out, mean.len()], &p)?),
        ];
        let metadata = std::collections::HashMap::from([("panoloc".to_string(), serde_json::to_string(info)?)]);
        Ok(safetensors::serialize(tensors, Some(metadata))?)
    }

    pub fn from_bytes(bytes: &[u8]) -> anyhow::Result<Self> {
        let (mean, _) = read_f32(bytes, "mean")?;
        let (projection, shape) = read_f32(bytes, "projection")?;
        let [out_dim, in_dim] = shape[..] else { bail!("projection must be [d, D], got {shape:?}") };
        if in_dim != mean.len() {
            bail!("projection is [{out_dim}, {in_dim}] but the mean has {}", mean.len());
        }
        let info = serde_json::from_str(&read_info(bytes)?).context("whitening metadata")?;
        Ok(Self { in_dim, out_dim, mean, projection, info, hash: TableHash::of(bytes) })
    }

    pub fn resolve(kind: ProjectionKind, hash: TableHash) -> anyhow::Result<Arc<Self>> {
        let builtin = match kind {
            ProjectionKind::Pca => BUILTIN_WHITENINGS,
            ProjectionKind::Head => &[],
        };
        Ok(Arc::new(Self::from_bytes(&resolve_bytes(builtin, kind.name(), hash)?)?))
    }

    /// Copies a table file into the tables directory under its kind and hash and returns it.
    pub fn install(kind: ProjectionKind, path: &Path) -> anyhow::Result<Self> {
        let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        Self::install_bytes(kind, &bytes).with_context(|| format!("reading {}", path.display()))
    }

    /// Writes a table's bytes into the tables directory under its kind and hash and returns it.
    pub fn install_bytes(kind: ProjectionKind, bytes: &[u8]) -> anyhow::Result<Self> {
        let whitening = Self::from_bytes(bytes)?;
        install_bytes(kind.name(), whitening.hash, bytes)?;
        Ok(whitening)
    }

    /// How an encoder configuration names this table as `kind`.
    pub fn reference(&self, kind: ProjectionKind) -> super::WhitenRef {
        super::WhitenRef { kind, dims: self.out_dim, hash: self.hash }
    }

    /// Projects each row of `rows` [n * in_dim] and L2-normalises it: [n * out_dim].
    pub fn apply(&self, rows: &[f32]) -> Vec<f32> {
        let mut out = vec![0f32; rows.len() / self.in_dim * self.out_dim];
        out.par_chunks_mut(self.out_dim).zip(rows.par_chunks(self.in_dim)).for_each(|(y, x)| {
            let centred: Vec<f32> = x.iter().zip(&self.mean).map(|(a, m)| a - m).collect();
            for (v, row) in y.iter_mut().zip(self.projection.chunks_exact(self.in_dim)) {
                *v = row.iter().zip(&centred).map(|(a, b)| a * b).sum();
            }
            normalise(y);
        });
        out
    }
}

/// Fits PCA on `data` [n * dim]: the mean and the [out_dim * dim] projection onto the top
/// `out_dim` principal axes, each axis scaled by (its variance + eps)^(-power / 2) (`power` 1
/// whitens, 0 only rotates and truncates). `out_dim` must be below n.
pub fn fit_pca(data: &[f32], dim: usize, out_dim: usize, power: f64) -> anyhow::Result<(Vec<f32>, Vec<f32>)> {
    let n = data.len() / dim;
    if n < 2 || out_dim >= n || data.len() != n * dim {
        bail!("PCA to {out_dim} dimensions needs more than {out_dim} samples, got {n}");
    }
    let mut mean = vec![0f64; dim];
    for row in data.chunks_exact(dim) {
        mean.iter_mut().zip(row).for_each(|(m, &v)| *m += f64::from(v));
    }
    mean.iter_mut().for_each(|m| *m /= n as f64);
    let centred: Vec<f32> =
        data.chunks_exact(dim).flat_map(|row| row.iter().zip(&mean).map(|(&v, m)| (f64::from(v) - m) as f32)).collect();
    // Gram matrix of the centred samples, n x n.
    let mut gram = vec![0f64; n * n];
    gram.par_chunks_mut(n).enumerate().for_each(|(i, out)| {
        let a = &centred[i * dim..(i + 1) * dim];
        for (j, g) in out.iter_mut().enumerate() {
            let b = &centred[j * dim..(j + 1) * dim];
            *g = a.iter().zip(b).map(|(x, y)| f64::from(*x) * f64::from(*y)).sum();
        }
    });
    let (values, vectors) = symmetric_eigen(gram, n);
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| values[b].total_cmp(&values[a]));
    let total: f64 = values.iter().map(|v| v.max(0.0)).sum();
    let eps = 1e-6 * total / n as f64;
    let mut projection = vec![0f32; out_dim * dim];
    projection.par_chunks_mut(dim).zip(&order[..out_dim]).for_each(|(row, &c)| {
        // Axis = centredᵀ u / sqrt(λ) (unit), variance = λ / (n - 1).
        let lambda = values[c].max(0.0);
        let u = &vectors[c * n..(c + 1) * n];
        let variance = lambda / (n - 1) as f64;
        let scale = (variance + eps).powf(-power / 2.0) / (lambda + 1e-30).sqrt();
        let mut axis = vec![0f64; dim];
        for (x, &w) in centred.chunks_exact(dim).zip(u) {
            axis.iter_mut().zip(x).for_each(|(a, &v)| *a += w * f64::from(v));
        }
        row.iter_mut().zip(&axis).for_each(|(r, a)| *r = (a * scale) as f32);
    });
    Ok((mean.into_iter().map(|m| m as f32).collect(), projection))
}

/// Eigenvalues and eigenvectors (rows of the returned [n * n]) of a symmetric row-major matrix,
/// by nalgebra's Householder tridiagonalisation and implicit QR. It replaced cyclic Jacobi, whose
/// column updates stride the matrix: at n = 1,600 (a gallery's 100 panoramas of 16 windows)
/// Jacobi had not finished after 15 minutes.
fn symmetric_eigen(a: Vec<f64>, n: usize) -> (Vec<f64>, Vec<f64>) {
    let eigen = nalgebra::DMatrix::from_row_slice(n, n, &a).symmetric_eigen();
    // Column-major storage: eigenvector j (column j) is the j-th run of n values.
    (eigen.eigenvalues.iter().copied().collect(), eigen.eigenvectors.as_slice().to_vec())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    #[test]
    fn the_eigen_decomposition_reconstructs_a_symmetric_matrix() {
        let n = 40;
        let mut rng = Rng::new(3);
        let mut a = vec![0f64; n * n];
        for i in 0..n {
            for j in i..n {
                let x = rng.next_f64() - 0.5;
                a[i * n + j] = x;
                a[j * n + i] = x;
            }
        }
        let (values, vectors) = symmetric_eigen(a.clone(), n);
        for i in 0..n {
            for j in 0..n {
                let r: f64 = (0..n).map(|k| vectors[k * n + i] * values[k] * vectors[k * n + j]).sum();
                assert!((r - a[i * n + j]).abs() < 1e-9, "({i},{j}) {r} vs {}", a[i * n + j]);
            }
        }
    }

    #[test]
    fn pca_whitening_decorrelates_and_equalises_the_kept_axes() {
        // 200 samples in 4-D with variances 9, 4, 1, 0.01 along rotated axes.
        let mut rng = Rng::new(11);
        let (s, c) = (0.6f32, 0.8f32);
        let mut data = Vec::new();
        for _ in 0..200 {
            let z: Vec<f32> = [3.0, 2.0, 1.0, 0.1].iter().map(|sd| sd * (rng.next_f64() as f32 - 0.5) * 3.46).collect();
            data.extend([c * z[0] - s * z[1], s * z[0] + c * z[1], z[2] + 5.0, z[3]]);
        }
        let (mean, projection) = fit_pca(&data, 4, 3, 1.0).unwrap();
        assert!((mean[2] - 5.0).abs() < 0.3);
        let projected: Vec<Vec<f32>> = data
            .chunks_exact(4)
            .map(|x| {
                projection
                    .chunks_exact(4)
                    .map(|p| p.iter().zip(x).zip(&mean).map(|((a, b), m)| a * (b - m)).sum())
                    .collect()
            })
            .collect();
        for i in 0..3 {
            for j in 0..3 {
                let cov: f32 = projected.iter().map(|y| y[i] * y[j]).sum::<f32>() / 199.0;
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((cov - want).abs() < 0.05, "cov[{i}][{j}] = {cov}");
            }
        }
        assert!(fit_pca(&data[..12], 4, 3, 1.0).is_err(), "3 samples cannot give 3 axes");
    }

    #[test]
    fn whitening_files_round_trip_and_rows_come_out_unit() {
        let info = WhiteningInfo { input: "x".into(), fitted_with: String::new() };
        let bytes = Whitening::to_bytes(&[1., 0.], &[2., 0., 0., 3.], &info).unwrap();
        let w = Whitening::from_bytes(&bytes).unwrap();
        assert_eq!((w.in_dim, w.out_dim, w.hash), (2, 2, TableHash::of(&bytes)));
        let y = w.apply(&[2., 1., 1., 1.]);
        assert!((y[0] - 2. / 13f32.sqrt()).abs() < 1e-6 && (y[1] - 3. / 13f32.sqrt()).abs() < 1e-6, "{y:?}");
        assert!(y[2] == 0.0 && (y[3] - 1.0).abs() < 1e-6, "{y:?}");
    }
}
