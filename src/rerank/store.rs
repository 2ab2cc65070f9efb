//! The windows' local features, in a sidecar of the gallery directory (`local/`).
//!
//! - `local/LOCAL.json`: what the features are: the gallery's encoder id, the projection
//!   (`rp64-s1`: [`super::Projection::pinned`]), the input and stored dimensions and the grid.
//! - `local/ab/<sha256>.lf`: one panorama's windows, keyed by its image's sha256 (so the file
//!   needs no catalog row and survives re-ids): the magic `PLLF0001`, then windows, rows, cols
//!   and dim as little-endian u32, then each window's `rows * cols * dim` int8 values in window
//!   order.
//!
//! Every file is written through [`durable`] (`.part`, fsync, rename). The indexer writes a
//! panorama's file before its catalog commit, so a committed panorama has its features unless
//! they were never asked for; a panorama without a file is simply not re-scored. The gallery's
//! sweep never looks under `local/`.

use std::fs::{self, File};
use std::io::Write;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail, ensure};
use serde::{Deserialize, Serialize};

use super::{LOCAL_DIM, LocalFeatures, PROJECTION_SEED, Projection, quantize};
use crate::durable;
use crate::encoder::EncoderId;

pub const DIR: &str = "local";
const META: &str = "LOCAL.json";
const MAGIC: &[u8; 8] = b"PLLF0001";
const HEADER: usize = 8 + 4 * 4;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LocalMeta {
    pub encoder: EncoderId,
    pub projection: String,
    pub in_dim: usize,
    pub dim: usize,
    /// (rows, cols) of patches per window.
    pub grid: (usize, usize),
}

impl LocalMeta {
    pub fn pinned(encoder: EncoderId, in_dim: usize, grid: (usize, usize)) -> Self {
        let dim = LOCAL_DIM.min(in_dim);
        Self { encoder, projection: format!("rp{dim}-s{PROJECTION_SEED}"), in_dim, dim, grid }
    }

    pub fn window_bytes(&self) -> usize {
        self.grid.0 * self.grid.1 * self.dim
    }
}

/// An opened sidecar.
#[derive(Debug, Clone)]
pub struct LocalStore {
    dir: PathBuf,
    meta: LocalMeta,
    projection: Projection,
}

impl LocalStore {
    /// Opens the sidecar of `gallery_dir`; None when the gallery has none. Refuses one made for
    /// another encoder.
    pub fn open(gallery_dir: &Path, encoder: &EncoderId) -> anyhow::Result<Option<Self>> {
        let dir = gallery_dir.join(DIR);
        let meta_path = dir.join(META);
        let text = match fs::read_to_string(&meta_path) {
            Ok(text) => text,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(e).with_context(|| format!("reading {}", meta_path.display())),
        };
        let meta: LocalMeta =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", meta_path.display()))?;
        encoder.ensure_same(&meta.encoder).context("the gallery's local features")?;
        let expected = LocalMeta::pinned(meta.encoder.clone(), meta.in_dim, meta.grid);
        ensure!(meta == expected, "local features {meta:?} are not the pinned projection {expected:?}");
        Ok(Some(Self::new(dir, meta)))
    }

    /// Opens the sidecar, creating it for `meta` if the gallery has none.
    pub fn create(gallery_dir: &Path, meta: LocalMeta) -> anyhow::Result<Self> {
        if let Some(store) = Self::open(gallery_dir, &meta.encoder)? {
            ensure!(store.meta == meta, "the gallery's local features are {:?}, not {meta:?}", store.meta);
            return Ok(store);
        }
        let dir = gallery_dir.join(DIR);
        fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let bytes = serde_json::to_vec_pretty(&meta)?;
        durable::write_atomic(&dir.join(META), |f| Ok(f.write_all(&bytes)?))?;
        Ok(Self::new(dir, meta))
    }

    fn new(dir: PathBuf, meta: LocalMeta) -> Self {
        let projection = Projection::pinned(meta.in_dim);
        Self { dir, meta, projection }
    }

    pub fn meta(&self) -> &LocalMeta {
        &self.meta
    }

    pub fn projection(&self) -> &Projection {
        &self.projection
    }

    fn path(&self, sha256: &str) -> PathBuf {
        let shard = sha256.get(..2).unwrap_or("__");
        self.dir.join(shard).join(format!("{sha256}.lf"))
    }

    pub fn contains(&self, sha256: &str) -> bool {
        self.path(sha256).is_file()
    }

    /// One panorama's local-features file, in memory: its windows' patch features (`windows[i]` is
    /// window i's [rows*cols, in_dim] patches) projected and quantised. Writers keep it (a retry
    /// after a full disk needs no re-encoding) and store it with [`LocalStore::write_file`].
    pub fn encode_panorama(&self, windows: &[Vec<f32>]) -> anyhow::Result<Vec<u8>> {
        let (rows, cols) = self.meta.grid;
        let mut bytes = Vec::with_capacity(HEADER + windows.len() * self.meta.window_bytes());
        bytes.extend_from_slice(MAGIC);
        for v in [windows.len(), rows, cols, self.meta.dim] {
            bytes.extend_from_slice(&u32::try_from(v)?.to_le_bytes());
        }
        for patches in windows {
            ensure!(patches.len() == rows * cols * self.meta.in_dim, "a window's patches do not fill the grid");
            let q = quantize(&self.projection.apply(patches, self.meta.grid));
            bytes.extend(q.iter().map(|&b| b as u8));
        }
        Ok(bytes)
    }

    /// Stores what [`LocalStore::encode_panorama`] made for the image `sha256` (crash-safe).
    pub fn write_file(&self, sha256: &str, bytes: &[u8]) -> anyhow::Result<()> {
        let path = self.path(sha256);
        let shard = path.parent().context("a shard directory")?;
        durable::create_dir_all(shard)?;
        durable::write_atomic(&path, |f| Ok(f.write_all(bytes)?))
    }

    /// Window `index`'s features of the panorama with image `sha256`; None when none is stored.
    pub fn read_window(&self, sha256: &str, index: u32) -> anyhow::Result<Option<LocalFeatures>> {
        let path = self.path(sha256);
        let file = match File::open(&path) {
            Ok(file) => file,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(e).with_context(|| format!("opening {}", path.display())),
        };
        let mut header = [0u8; HEADER];
        file.read_exact_at(&mut header, 0).with_context(|| format!("reading {}", path.display()))?;
        if &header[..8] != MAGIC {
            bail!("{} is not a local-features file", path.display());
        }
        let field = |i: usize| u32::from_le_bytes(header[8 + 4 * i..12 + 4 * i].try_into().expect("4 bytes")) as usize;
        let (windows, rows, cols, dim) = (field(0), field(1), field(2), field(3));
        ensure!((rows, cols) == self.meta.grid && dim == self.meta.dim, "{} has another layout", path.display());
        if index as usize >= windows {
            return Ok(None);
        }
        let size = self.meta.window_bytes();
        let mut data = vec![0u8; size];
        file.read_exact_at(&mut data, (HEADER + index as usize * size) as u64)
            .with_context(|| format!("reading window {index} of {}", path.display()))?;
        let values: Vec<i8> = data.into_iter().map(|b| b as i8).collect();
        Ok(Some(super::dequantize(&values, self.meta.grid, dim)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    #[test]
    fn stores_and_reads_windows_and_refuses_other_encoders() {
        let dir = tempfile::tempdir().unwrap();
        let id = EncoderId("dinov2-s14.b7v/vlad32-03e5c0b4/224x224+crop/bilinear".into());
        assert!(LocalStore::open(dir.path(), &id).unwrap().is_none(), "no sidecar, no re-ranking");
        let meta = LocalMeta::pinned(id.clone(), 32, (2, 3));
        let store = LocalStore::create(dir.path(), meta.clone()).unwrap();
        assert_eq!(meta.window_bytes(), 2 * 3 * LOCAL_DIM.min(32));
        let mut rng = Rng::new(3);
        let windows: Vec<Vec<f32>> = (0..4).map(|_| (0..6 * 32).map(|_| rng.gaussian() as f32).collect()).collect();
        let sha = "ab".repeat(32);
        assert!(!store.contains(&sha));
        store.write_file(&sha, &store.encode_panorama(&windows).unwrap()).unwrap();
        let reopened = LocalStore::open(dir.path(), &id).unwrap().unwrap();
        let w2 = reopened.read_window(&sha, 2).unwrap().unwrap();
        let direct = store.projection().apply(&windows[2], (2, 3));
        assert_eq!(w2.grid, (2, 3));
        for (a, b) in w2.values.iter().zip(&direct.values) {
            assert!((a - b).abs() < 0.02, "{a} against {b}");
        }
        assert!(reopened.read_window(&sha, 4).unwrap().is_none());
        assert!(reopened.read_window(&"cd".repeat(32), 0).unwrap().is_none());
        assert!(LocalStore::open(dir.path(), &EncoderId("mobilenetv2/mean/224x224/bilinear".into())).is_err());
    }
}
