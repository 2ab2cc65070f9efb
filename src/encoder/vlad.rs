//! VLAD over transformer patch features, as AnyLoc does (Keetha et al. 2023), and its pinned
//! vocabularies.
//!
//! Each patch feature is L2-normalised and hard-assigned to its nearest centre by cosine; the
//! residuals (feature minus centre) are summed per centre, each centre's sum is L2-normalised
//! (intra-normalisation; a centre that got no patch stays zero), and the K x D result is flattened
//! and L2-normalised as a whole.
//!
//! A vocabulary is a small safetensors file (`centres` [K, D], unit rows, and a `panoloc` metadata
//! entry naming the readout it was fitted on). It is named by the first 8 hex digits of the
//! file's sha256, which the encoder id carries (`vlad32-1a2b3c4d`), so descriptors made with two
//! vocabularies are never compared. The vocabularies shipped with panoloc are compiled in; others
//! (fitted with `panoloc vocab fit`) are kept under `$PANOLOC_HOME/tables/` by their hash.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, bail};
use rayon::prelude::*;
use safetensors::{Dtype, SafeTensors, tensor::TensorView};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::rng::Rng;

/// The vocabularies that ship with panoloc, compiled in: 32 centres over the value facet of
/// DINOv2 blocks 8 and 7, fitted on the training (odd) split by `panoloc vocab fit` (the command
/// is in docs/RESULTS.md, "VLAD (issue 13)").
const BUILTIN_VOCABULARIES: &[&[u8]] =
    &[include_bytes!("vocab/dinov2-s14-b8v-k32.safetensors"), include_bytes!("vocab/dinov2-s14-b7v-k32.safetensors")];

/// Whether the vocabulary of this hash is compiled in.
pub(crate) fn is_builtin_vocabulary(hash: TableHash) -> bool {
    builtin_table(BUILTIN_VOCABULARIES, hash).is_some()
}

/// The compiled-in table of this hash, if one of `builtin` is.
pub(crate) fn builtin_table<'a>(builtin: &[&'a [u8]], hash: TableHash) -> Option<&'a [u8]> {
    builtin.iter().copied().find(|bytes| TableHash::of(bytes) == hash)
}

/// The first 32 bits of a pinned file's sha256, written as 8 hex digits in encoder ids.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct TableHash(pub u32);

impl TableHash {
    pub fn of(bytes: &[u8]) -> Self {
        let digest = Sha256::digest(bytes);
        Self(u32::from_be_bytes([digest[0], digest[1], digest[2], digest[3]]))
    }

    pub fn parse(hex: &str) -> anyhow::Result<Self> {
        if hex.len() != 8 || !hex.bytes().all(|b| b.is_ascii_hexdigit() && !b.is_ascii_uppercase()) {
            bail!("expected 8 lower-case hex digits, got {hex:?}");
        }
        Ok(Self(u32::from_str_radix(hex, 16)?))
    }
}

impl std::fmt::Display for TableHash {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:08x}", self.0)
    }
}

/// Where pinned tables that are not compiled in live: `$PANOLOC_HOME/tables`.
pub fn tables_dir() -> PathBuf {
    crate::home::home_dir().join("tables")
}

/// What a vocabulary was fitted on, stored in its file so a mismatched use is refused.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct VocabularyInfo {
    /// The readout, as the encoder id's first part writes it, e.g. `dinov2-s14.b8v`.
    pub readout: String,
    /// How it was fitted (the command line), for the record.
    pub fitted_with: String,
}

/// K unit-length centres of D dimensions.
#[derive(Debug, Clone)]
pub struct Vocabulary {
    pub k: usize,
    pub dim: usize,
    /// [k * dim], row-major, unit rows.
    pub centres: Vec<f32>,
    pub info: VocabularyInfo,
    pub hash: TableHash,
}

impl Vocabulary {
    /// The pinned file's bytes: deterministic for the same centres and info.
    pub fn to_bytes(centres: &[f32], k: usize, info: &VocabularyInfo) -> anyhow::Result<Vec<u8>> {
        let dim = centres.len() / k;
        let data: Vec<u8> = centres.iter().flat_map(|v| v.to_le_bytes()).collect();
        let view = TensorView::new(Dtype::F32, vec![k, dim], &data)?;
        let metadata = HashMap::from([("panoloc".to_string(), serde_json::to_string(info)?)]);
        Ok(safetensors::serialize([("centres", view)], Some(metadata))?)
    }

    pub fn from_bytes(bytes: &[u8]) -> anyhow::Result<Self> {
        let (centres, shape) = read_f32(bytes, "centres")?;
        let [k, dim] = shape[..] else { bail!("vocabulary centres must be [K, D], got {shape:?}") };
        let info = serde_json::from_str(&read_info(bytes)?).context("vocabulary metadata")?;
        Ok(Self { k, dim, centres, info, hash: TableHash::of(bytes) })
    }

    /// The vocabulary of this hash: compiled in, or fitted earlier into [`tables_dir`].
    pub fn resolve(hash: TableHash) -> anyhow::Result<Arc<Self>> {
        resolve_bytes(BUILTIN_VOCABULARIES, "vocab", hash).and_then(|bytes| Ok(Arc::new(Self::from_bytes(&bytes)?)))
    }

    /// The compiled-in vocabulary for a readout and K, if one ships.
    pub fn builtin_for(readout: &str, k: usize) -> Option<Self> {
        BUILTIN_VOCABULARIES
            .iter()
            .filter_map(|bytes| Self::from_bytes(bytes).ok())
            .find(|v| v.info.readout == readout && v.k == k)
    }

    /// Copies a vocabulary file into [`tables_dir`] under its hash, so encoders can find it by the
    /// hash their id names, and returns it.
    pub fn install(path: &Path) -> anyhow::Result<Self> {
        let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        let vocab = Self::from_bytes(&bytes).with_context(|| format!("reading {}", path.display()))?;
        install_bytes("vocab", vocab.hash, &bytes)?;
        Ok(vocab)
    }
}

/// The vocabulary an encoder configuration asks for by readout and K: `file` if given (installed
/// into [`tables_dir`] so the gallery finds it again by hash), else the compiled-in one.
pub fn choose(readout: &str, k: usize, file: Option<&Path>) -> anyhow::Result<Vocabulary> {
    let vocab = match file {
        Some(path) => Vocabulary::install(path)?,
        None => Vocabulary::builtin_for(readout, k).with_context(|| {
            format!(
                "no VLAD vocabulary of {k} centres ships for {readout}; fit one with `panoloc vocab fit` \
                 and pass it with --vocab FILE"
            )
        })?,
    };
    if vocab.k != k || vocab.info.readout != readout {
        bail!(
            "vocabulary {} has {} centres fitted on {}, not {k} on {readout}",
            vocab.hash,
            vocab.k,
            vocab.info.readout
        );
    }
    Ok(vocab)
}

/// Reads one f32 tensor from safetensors bytes.
pub(crate) fn read_f32(bytes: &[u8], name: &str) -> anyhow::Result<(Vec<f32>, Vec<usize>)> {
    let tensors = SafeTensors::deserialize(bytes)?;
    let view = tensors.tensor(name)?;
    if view.dtype() != Dtype::F32 {
        bail!("{name} must be f32, got {:?}", view.dtype());
    }
    let values = view.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
    Ok((values, view.shape().to_vec()))
}

/// The `panoloc` metadata entry of safetensors bytes.
pub(crate) fn read_info(bytes: &[u8]) -> anyhow::Result<String> {
    let (_, metadata) = SafeTensors::read_metadata(bytes)?;
    metadata.metadata().as_ref().and_then(|m| m.get("panoloc")).cloned().context("no panoloc metadata")
}

/// The bytes of the pinned table `hash`: one of `builtin`, or `tables_dir()/{kind}-{hash}.safetensors`
/// if its sha256 still matches.
pub(crate) fn resolve_bytes(builtin: &[&[u8]], kind: &str, hash: TableHash) -> anyhow::Result<Vec<u8>> {
    if let Some(bytes) = builtin_table(builtin, hash) {
        return Ok(bytes.to_vec());
    }
    let path = tables_dir().join(format!("{kind}-{hash}.safetensors"));
    let bytes = std::fs::read(&path).with_context(|| {
        format!("no {kind} table {hash}: not compiled in and not in {} (fit or install it first)", path.display())
    })?;
    if TableHash::of(&bytes) != hash {
        bail!("{} does not hash to {hash}; refit or reinstall it", path.display());
    }
    Ok(bytes)
}

/// Writes a table into [`tables_dir`] under its hash (`.part`, fsync, rename).
pub(crate) fn install_bytes(kind: &str, hash: TableHash, bytes: &[u8]) -> anyhow::Result<PathBuf> {
    let dir = tables_dir();
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let path = dir.join(format!("{kind}-{hash}.safetensors"));
    crate::durable::write_atomic(&path, |file| Ok(std::io::Write::write_all(file, bytes)?))?;
    Ok(path)
}

/// L2-normalises `v` in place (a zero vector stays zero).
pub(crate) fn normalise(v: &mut [f32]) {
    let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if norm > 1e-12 {
        v.iter_mut().for_each(|x| *x /= norm);
    }
}

/// The index of the centre with the largest dot product with `x` (ties: the first).
fn nearest(x: &[f32], centres: &[f32], dim: usize) -> usize {
    let mut best = (0, f32::NEG_INFINITY);
    for (c, centre) in centres.chunks_exact(dim).enumerate() {
        let dot: f32 = x.iter().zip(centre).map(|(a, b)| a * b).sum();
        if dot > best.1 {
            best = (c, dot);
        }
    }
    best.0
}

/// VLAD of one image's `patches` [n * dim] against `vocab`: [k * dim], unit length (or zero if
/// there are no patches).
pub fn vlad(patches: &[f32], vocab: &Vocabulary) -> Vec<f32> {
    let dim = vocab.dim;
    let mut sums = vec![0f32; vocab.k * dim];
    let mut x = vec![0f32; dim];
    for patch in patches.chunks_exact(dim) {
        x.copy_from_slice(patch);
        normalise(&mut x);
        let c = nearest(&x, &vocab.centres, dim);
        let centre = &vocab.centres[c * dim..(c + 1) * dim];
        for ((s, &v), &m) in sums[c * dim..(c + 1) * dim].iter_mut().zip(&x).zip(centre) {
            *s += v - m;
        }
    }
    sums.chunks_exact_mut(dim).for_each(normalise);
    normalise(&mut sums);
    sums
}

/// VLAD of a batch of images' patches [B * n * dim], one row [B * k * dim] per image.
pub fn vlad_batch(patches: &[f32], images: usize, vocab: &Vocabulary) -> Vec<f32> {
    let per_image = patches.len() / images.max(1);
    let out: Vec<Vec<f32>> = patches.par_chunks(per_image.max(1)).map(|p| vlad(p, vocab)).collect();
    out.concat()
}

/// Spherical k-means on `data` [n * dim] (rows are L2-normalised first): k-means++ seeding by
/// cosine distance from `seed`, then `iterations` rounds of hard assignment (largest dot product)
/// and re-normalised means, stopping early when no assignment changes. An emptied centre is
/// re-seeded with the point farthest from its own centre. Returns [k * dim] unit centres; the same
/// data and seed give the same centres, bit for bit.
pub fn spherical_kmeans(data: &[f32], dim: usize, k: usize, iterations: usize, seed: u64) -> anyhow::Result<Vec<f32>> {
    let n = data.len() / dim;
    if n < k || k == 0 || data.len() != n * dim {
        bail!("k-means needs at least k = {k} points of {dim} dimensions, got {} values", data.len());
    }
    let mut points = data.to_vec();
    points.par_chunks_mut(dim).for_each(normalise);
    let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>();
    let mut rng = Rng::new(seed);

    // k-means++: each next centre drawn with probability proportional to its cosine distance
    // (1 - dot) from the nearest centre so far.
    let mut centres = Vec::with_capacity(k * dim);
    let first = rng.below(n);
    centres.extend_from_slice(&points[first * dim..(first + 1) * dim]);
    let mut distance: Vec<f32> = points.par_chunks(dim).map(|p| (1.0 - dot(p, &centres[..dim])).max(0.0)).collect();
    for c in 1..k {
        let total: f64 = distance.iter().map(|&d| f64::from(d)).sum();
        let pick = if total <= 0.0 {
            rng.below(n)
        } else {
            let mut target = rng.next_f64() * total;
            distance
                .iter()
                .position(|&d| {
                    target -= f64::from(d);
                    target < 0.0
                })
                .unwrap_or(n - 1)
        };
        centres.extend_from_slice(&points[pick * dim..(pick + 1) * dim]);
        let centre = &centres[c * dim..];
        distance
            .par_iter_mut()
            .zip(points.par_chunks(dim))
            .for_each(|(d, p)| *d = d.min((1.0 - dot(p, centre)).max(0.0)));
    }

    let mut assignment = vec![usize::MAX; n];
    for _ in 0..iterations {
        let next: Vec<usize> = points.par_chunks(dim).map(|p| nearest(p, &centres, dim)).collect();
        let changed = next != assignment;
        assignment = next;
        if !changed {
            break;
        }
        let mut sums = vec![0f32; k * dim];
        let mut counts = vec![0usize; k];
        for (p, &c) in points.chunks_exact(dim).zip(&assignment) {
            counts[c] += 1;
            sums[c * dim..(c + 1) * dim].iter_mut().zip(p).for_each(|(s, v)| *s += v);
        }
        for c in 0..k {
            if counts[c] == 0 {
                // The point least like its own centre starts this one.
                let far = (0..n)
                    .map(|i| {
                        let own = assignment[i];
                        (i, dot(&points[i * dim..(i + 1) * dim], &centres[own * dim..(own + 1) * dim]))
                    })
                    .min_by(|a, b| a.1.total_cmp(&b.1))
                    .map(|(i, _)| i)
                    .unwrap_or(0);
                sums[c * dim..(c + 1) * dim].copy_from_slice(&points[far * dim..(far + 1) * dim]);
            }
        }
        sums.chunks_exact_mut(dim).for_each(normalise);
        centres = sums;
    }
    Ok(centres)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn vocab(centres: Vec<f32>, dim: usize) -> Vocabulary {
        let k = centres.len() / dim;
        let info = VocabularyInfo { readout: "test".into(), fitted_with: String::new() };
        Vocabulary { k, dim, centres, info, hash: TableHash(0) }
    }

    fn close(a: &[f32], b: &[f32]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5)
    }

    #[test]
    fn vlad_assigns_sums_residuals_and_normalises_per_centre_and_overall() {
        // Three centres in 3-D: x, y, z. Centre z gets no patch.
        let v = vocab(vec![1., 0., 0., 0., 1., 0., 0., 0., 1.], 3);
        // Two patches near x (one scaled: features are normalised first), one near y.
        let s = 0.6f32;
        let patches = [10. * 0.8, 10. * s, 0., 0.8, 0., s, 0.1, 1., 0.];
        let d = vlad(&patches, &v);
        assert_eq!(d.len(), 9);
        // Residuals for x: (0.8-1, 0.6, 0) + (0.8-1, 0, 0.6) = (-0.4, 0.6, 0.6), normalised.
        let n = (0.16f32 + 0.36 + 0.36).sqrt();
        let x = [-0.4 / n, 0.6 / n, 0.6 / n];
        // For y: (0.1, 1, 0) normalised minus (0, 1, 0), normalised.
        let m = (0.01f32 + 1.0).sqrt();
        let mut y = [0.1 / m, 1.0 / m - 1.0, 0.0];
        normalise(&mut y);
        // Two unit blocks and one zero block: the whole is scaled by 1/sqrt(2).
        let r = std::f32::consts::FRAC_1_SQRT_2;
        let want: Vec<f32> = x.iter().chain(&y).map(|v| v * r).chain([0., 0., 0.]).collect();
        assert!(close(&d, &want), "{d:?} != {want:?}");
        assert!((d.iter().map(|v| v * v).sum::<f32>() - 1.0).abs() < 1e-5);
    }

    #[test]
    fn vlad_picks_the_nearest_centre_by_cosine_not_by_distance() {
        // A long vector along x is nearer (Euclidean) to the centre (0.6, 0.8)*... but by cosine
        // it belongs to x; after normalisation it equals x, so its residual is zero there.
        let v = vocab(vec![1., 0., 0.6, 0.8], 2);
        let d = vlad(&[5., 0.1], &v);
        assert!(d[2..].iter().all(|&x| x == 0.0), "{d:?}");
        assert!(d[..2].iter().any(|&x| x != 0.0), "{d:?}");
    }

    #[test]
    fn vlad_of_a_batch_is_per_image() {
        let v = vocab(vec![1., 0., 0., 1.], 2);
        let a = [1., 0.2, 0.3, 1.];
        let b = [0.5, 1., 1., 0.1];
        let batch: Vec<f32> = a.iter().chain(&b).copied().collect();
        let out = vlad_batch(&batch, 2, &v);
        assert!(close(&out[..4], &vlad(&a, &v)) && close(&out[4..], &vlad(&b, &v)));
    }

    #[test]
    fn kmeans_is_deterministic_for_a_seed_and_finds_separated_clusters() {
        let mut rng = Rng::new(7);
        let axes = [[1f32, 0., 0.], [0., 1., 0.], [0., 0., 1.]];
        let mut data = Vec::new();
        for i in 0..300 {
            let a = axes[i % 3];
            data.extend(a.iter().map(|&v| v + 0.1 * (rng.next_f64() as f32 - 0.5)));
        }
        let c1 = spherical_kmeans(&data, 3, 3, 50, 42).unwrap();
        let c2 = spherical_kmeans(&data, 3, 3, 50, 42).unwrap();
        assert_eq!(c1, c2);
        for axis in axes {
            let best =
                c1.chunks_exact(3).map(|c| c.iter().zip(&axis).map(|(a, b)| a * b).sum::<f32>()).fold(0f32, f32::max);
            assert!(best > 0.99, "{c1:?}");
        }
        for c in c1.chunks_exact(3) {
            assert!((c.iter().map(|v| v * v).sum::<f32>() - 1.0).abs() < 1e-5);
        }
        assert!(spherical_kmeans(&data[..6], 3, 3, 5, 1).is_err());
    }

    #[test]
    fn the_shipped_vocabularies_are_pinned_by_hash() {
        for (readout, hash) in [("dinov2-s14.b8v", "4a1a9a15"), ("dinov2-s14.b7v", "03e5c0b4")] {
            let v = Vocabulary::builtin_for(readout, 32).unwrap();
            assert_eq!((v.k, v.dim, v.hash.to_string().as_str()), (32, 384, hash), "{readout}");
            assert_eq!(Vocabulary::resolve(v.hash).unwrap().centres, v.centres);
            for c in v.centres.chunks_exact(v.dim) {
                assert!((c.iter().map(|x| x * x).sum::<f32>() - 1.0).abs() < 1e-4);
            }
            assert_eq!(choose(readout, 32, None).unwrap().hash, v.hash);
        }
        assert!(choose("dinov2-s14.b8v", 64, None).is_err(), "no 64-centre vocabulary ships");
        assert!(choose("dinov2-s14.b11", 32, None).is_err());
        assert!(Vocabulary::resolve(TableHash(0)).is_err());
    }

    #[test]
    fn vocabulary_files_round_trip_and_are_named_by_their_hash() {
        let info = VocabularyInfo { readout: "dinov2-s14.b8v".into(), fitted_with: "test".into() };
        let a = Vocabulary::to_bytes(&[1., 0., 0., 1.], 2, &info).unwrap();
        assert_eq!(a, Vocabulary::to_bytes(&[1., 0., 0., 1.], 2, &info).unwrap(), "deterministic bytes");
        let v = Vocabulary::from_bytes(&a).unwrap();
        assert_eq!((v.k, v.dim, v.centres.clone(), v.info.clone()), (2, 2, vec![1., 0., 0., 1.], info.clone()));
        assert_eq!(v.hash, TableHash::of(&a));
        let b = Vocabulary::from_bytes(&Vocabulary::to_bytes(&[0., 1., 1., 0.], 2, &info).unwrap()).unwrap();
        assert_ne!(v.hash, b.hash);
        assert_eq!(TableHash::parse(&v.hash.to_string()).unwrap(), v.hash);
        assert!(TableHash::parse("12345").is_err() && TableHash::parse("ABCDEF12").is_err());
    }
}
