//! The windows' local features as the store keeps them: one blob per panorama, the same bytes in
//! either store (a file of the embedded gallery's `local/` folder, a row of PostgreSQL's
//! `local_features`), read a window at a time by re-ranking.
//!
//! A blob is the magic `PLLF0001`, then windows, rows, cols and dim as little-endian u32, then each
//! window's `rows * cols * dim` int8 values in window order. What the values mean (the encoder, the
//! projection) is the gallery's [`LocalLayout`], kept once per gallery; the store checks each blob
//! against it when it is written, so a read needs only offsets. Re-ranking (`crate::rerank`) makes
//! and reads the values; the store only keeps them.
//!
//! The embedded sidecar ([`LocalFiles`]): `local/LOCAL.json` holds the layout, `local/ab/<sha256>.lf`
//! each panorama's blob, keyed by its image's sha256 (so a file needs no catalog row and survives
//! re-ids). Every file is written through [`durable`] before the panorama's catalog commit, so a
//! committed panorama has its features; a panorama without them is simply not re-scored. The
//! gallery's sweep never looks under `local/`.

use std::fs::{self, File};
use std::io::Write;
use std::ops::Range;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail, ensure};
use serde::{Deserialize, Serialize};

use crate::durable;
use crate::encoder::EncoderId;

/// The sidecar folder of a gallery directory.
pub const DIR: &str = "local";
const META: &str = "LOCAL.json";
const MAGIC: &[u8; 8] = b"PLLF0001";
/// Bytes before the first window's values.
pub const HEADER: usize = 8 + 4 * 4;

/// What a gallery's local features are: the encoder whose patches they come from, the projection
/// (named as re-ranking pins it), the input and stored dimensions and the patch grid of a window.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct LocalLayout {
    pub encoder: EncoderId,
    pub projection: String,
    pub in_dim: usize,
    pub dim: usize,
    /// (rows, cols) of patches per window.
    pub grid: (usize, usize),
}

impl LocalLayout {
    /// Bytes of one window's values.
    pub fn window_bytes(&self) -> usize {
        self.grid.0 * self.grid.1 * self.dim
    }

    /// Where window `index`'s values lie in a blob.
    pub fn window_range(&self, index: u32) -> Range<usize> {
        let start = HEADER + index as usize * self.window_bytes();
        start..start + self.window_bytes()
    }

    /// The blob header for `windows` windows of this layout.
    pub fn blob_header(&self, windows: usize) -> anyhow::Result<Vec<u8>> {
        let mut header = Vec::with_capacity(HEADER);
        header.extend_from_slice(MAGIC);
        for v in [windows, self.grid.0, self.grid.1, self.dim] {
            header.extend_from_slice(&u32::try_from(v)?.to_le_bytes());
        }
        Ok(header)
    }

    /// Refuses a blob that is not `windows` windows of this layout.
    pub fn check_blob(&self, blob: &[u8], windows: usize) -> anyhow::Result<()> {
        let (count, rows, cols, dim) = header_fields(blob).context("not a local-features blob")?;
        ensure!(
            (rows, cols) == self.grid && dim == self.dim,
            "local features of a {rows}x{cols} grid of {dim}-d patches, the gallery's are {:?} of {}-d",
            self.grid,
            self.dim
        );
        ensure!(count == windows, "local features for {count} windows, the panorama has {windows}");
        ensure!(blob.len() == HEADER + count * self.window_bytes(), "a local-features blob of the wrong length");
        Ok(())
    }
}

/// A blob header's (windows, rows, cols, dim); None when `bytes` does not start with one.
fn header_fields(bytes: &[u8]) -> Option<(usize, usize, usize, usize)> {
    if bytes.len() < HEADER || &bytes[..8] != MAGIC {
        return None;
    }
    let field = |i: usize| u32::from_le_bytes(bytes[8 + 4 * i..12 + 4 * i].try_into().expect("4 bytes")) as usize;
    Some((field(0), field(1), field(2), field(3)))
}

/// One window's int8 values from a blob's bytes at [`LocalLayout::window_range`].
pub fn values(bytes: &[u8]) -> Vec<i8> {
    bytes.iter().map(|&b| b as i8).collect()
}

/// The embedded gallery's sidecar of local features.
#[derive(Debug, Clone)]
pub struct LocalFiles {
    dir: PathBuf,
    layout: LocalLayout,
}

impl LocalFiles {
    /// The sidecar of `gallery_dir`; None when the gallery has none.
    pub fn open(gallery_dir: &Path) -> anyhow::Result<Option<Self>> {
        let dir = gallery_dir.join(DIR);
        let meta_path = dir.join(META);
        let text = match fs::read_to_string(&meta_path) {
            Ok(text) => text,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(e).with_context(|| format!("reading {}", meta_path.display())),
        };
        let layout = serde_json::from_str(&text).with_context(|| format!("parsing {}", meta_path.display()))?;
        Ok(Some(Self { dir, layout }))
    }

    /// The sidecar of `gallery_dir` for `layout`, created if the gallery has none; refused when it
    /// has one of another layout.
    pub fn create(gallery_dir: &Path, layout: &LocalLayout) -> anyhow::Result<Self> {
        if let Some(files) = Self::open(gallery_dir)? {
            ensure!(&files.layout == layout, "the gallery's local features are {:?}, not {layout:?}", files.layout);
            return Ok(files);
        }
        let dir = gallery_dir.join(DIR);
        durable::create_dir_all(&dir)?;
        let bytes = serde_json::to_vec_pretty(layout)?;
        durable::write_atomic(&dir.join(META), |f| Ok(f.write_all(&bytes)?))?;
        Ok(Self { dir, layout: layout.clone() })
    }

    pub fn layout(&self) -> &LocalLayout {
        &self.layout
    }

    fn path(&self, sha256: &str) -> PathBuf {
        let shard = sha256.get(..2).unwrap_or("__");
        self.dir.join(shard).join(format!("{sha256}.lf"))
    }

    pub fn contains(&self, sha256: &str) -> bool {
        self.path(sha256).is_file()
    }

    /// Stores the blob of the image `sha256` (crash-safe: `.part`, fsync, rename).
    pub fn write(&self, sha256: &str, blob: &[u8]) -> anyhow::Result<()> {
        let path = self.path(sha256);
        let shard = path.parent().context("a shard directory")?;
        durable::create_dir_all(shard)?;
        durable::write_atomic(&path, |f| Ok(f.write_all(blob)?))
    }

    /// The whole blob of the image `sha256`; None when none is stored.
    pub fn read(&self, sha256: &str) -> anyhow::Result<Option<Vec<u8>>> {
        let path = self.path(sha256);
        match fs::read(&path) {
            Ok(bytes) => Ok(Some(bytes)),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(e).with_context(|| format!("reading {}", path.display())),
        }
    }

    /// Window `index`'s values of the image `sha256`; None when none are stored for it.
    pub fn read_window(&self, sha256: &str, index: u32) -> anyhow::Result<Option<Vec<i8>>> {
        let path = self.path(sha256);
        let file = match File::open(&path) {
            Ok(file) => file,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(e).with_context(|| format!("opening {}", path.display())),
        };
        let mut header = [0u8; HEADER];
        file.read_exact_at(&mut header, 0).with_context(|| format!("reading {}", path.display()))?;
        let Some((windows, rows, cols, dim)) = header_fields(&header) else {
            bail!("{} is not a local-features file", path.display());
        };
        ensure!((rows, cols) == self.layout.grid && dim == self.layout.dim, "{} has another layout", path.display());
        if index as usize >= windows {
            return Ok(None);
        }
        let range = self.layout.window_range(index);
        let mut data = vec![0u8; range.len()];
        file.read_exact_at(&mut data, range.start as u64)
            .with_context(|| format!("reading window {index} of {}", path.display()))?;
        Ok(Some(values(&data)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layout() -> LocalLayout {
        LocalLayout {
            encoder: EncoderId("dinov2-s14.b7v/vlad32-03e5c0b4/224x224+crop/bilinear".into()),
            projection: "rp4-s1".into(),
            in_dim: 8,
            dim: 4,
            grid: (2, 3),
        }
    }

    fn blob(layout: &LocalLayout, windows: usize) -> Vec<u8> {
        let mut blob = layout.blob_header(windows).unwrap();
        blob.extend((0..windows * layout.window_bytes()).map(|i| (i % 251) as u8));
        blob
    }

    #[test]
    fn a_sidecar_keeps_its_layout_and_reads_a_window_at_a_time() {
        let dir = tempfile::tempdir().unwrap();
        assert!(LocalFiles::open(dir.path()).unwrap().is_none(), "no sidecar, no re-ranking");
        let layout = layout();
        let files = LocalFiles::create(dir.path(), &layout).unwrap();
        let sha = "ab".repeat(32);
        let bytes = blob(&layout, 3);
        layout.check_blob(&bytes, 3).unwrap();
        assert!(!files.contains(&sha));
        files.write(&sha, &bytes).unwrap();
        let reopened = LocalFiles::open(dir.path()).unwrap().unwrap();
        assert_eq!(reopened.layout(), &layout);
        let w1 = reopened.read_window(&sha, 1).unwrap().unwrap();
        assert_eq!(w1, values(&bytes[layout.window_range(1)]));
        assert_eq!(reopened.read(&sha).unwrap().unwrap(), bytes);
        assert!(reopened.read_window(&sha, 3).unwrap().is_none());
        assert!(reopened.read_window(&"cd".repeat(32), 0).unwrap().is_none());
        let other = LocalLayout { dim: 2, ..layout.clone() };
        assert!(LocalFiles::create(dir.path(), &other).is_err(), "one layout for good");
    }

    #[test]
    fn a_blob_of_another_shape_is_refused() {
        let layout = layout();
        assert!(layout.check_blob(&blob(&layout, 2), 3).is_err(), "window count");
        let other = LocalLayout { grid: (3, 2), ..layout.clone() };
        assert!(layout.check_blob(&blob(&other, 3), 3).is_err(), "grid");
        let mut short = blob(&layout, 3);
        short.pop();
        assert!(layout.check_blob(&short, 3).is_err(), "length");
        assert!(layout.check_blob(b"PLLF0001", 0).is_err(), "header");
    }
}
