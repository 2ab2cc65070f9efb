//! Descriptor segments: an immutable, memory-mapped, row-major matrix of window descriptors.
//!
//! Layout (little endian): a 256-byte header, then `count` rows of `dim` values of `dtype`.
//!
//! | offset | size | field |
//! |---|---|---|
//! | 0 | 8 | magic `PANOSEG\0` |
//! | 8 | 4 | format version (1) |
//! | 12 | 4 | dtype: 0 = f32, 1 = f16 |
//! | 16 | 4 | dim |
//! | 20 | 4 | length of the encoder id |
//! | 24 | 8 | count |
//! | 32 | ≤ 224 | encoder id, UTF-8 |
//!
//! A segment is written through a `.part` file and renamed into place once complete, so a crash
//! leaves either the whole segment or none of it. Rows are never changed after that.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, bail, ensure};
use half::f16;
use memmap2::Mmap;
use serde::{Deserialize, Serialize};

use crate::encoder::EncoderId;

const MAGIC: &[u8; 8] = b"PANOSEG\0";
const VERSION: u32 = 1;
const HEADER_LEN: usize = 256;
const MAX_ENCODER_ID: usize = HEADER_LEN - 32;
/// Far above any encoder's descriptor: a header that declares more is damaged, not believed (an
/// empty segment of 553 million dimensions passed the length check, and readers size buffers by it).
const MAX_DIM: usize = 1 << 20;

/// How descriptor values are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Dtype {
    F32,
    /// Half the bytes; descriptors are unit vectors, so f16's ~1e-3 relative error is harmless.
    F16,
}

impl Dtype {
    fn code(self) -> u32 {
        match self {
            Self::F32 => 0,
            Self::F16 => 1,
        }
    }

    fn from_code(code: u32) -> anyhow::Result<Self> {
        match code {
            0 => Ok(Self::F32),
            1 => Ok(Self::F16),
            other => bail!("unknown segment dtype {other}"),
        }
    }

    /// Bytes per value.
    pub fn size(self) -> usize {
        match self {
            Self::F32 => 4,
            Self::F16 => 2,
        }
    }
}

/// Appends rows to a new segment; nothing is visible until [`SegmentWriter::finish`].
pub struct SegmentWriter {
    path: PathBuf,
    part: PathBuf,
    out: BufWriter<File>,
    dtype: Dtype,
    dim: usize,
    count: u64,
    encoder: EncoderId,
}

impl SegmentWriter {
    pub fn create(path: &Path, encoder: &EncoderId, dim: usize, dtype: Dtype) -> anyhow::Result<Self> {
        ensure!(dim > 0 && dim <= MAX_DIM, "a segment needs a dimension in 1..={MAX_DIM}, got {dim}");
        ensure!(encoder.0.len() <= MAX_ENCODER_ID, "encoder id longer than {MAX_ENCODER_ID} bytes");
        let part = crate::durable::part_path(path);
        let file = File::create(&part).with_context(|| format!("creating {}", part.display()))?;
        let mut out = BufWriter::new(file);
        out.write_all(&[0u8; HEADER_LEN])?;
        Ok(Self { path: path.to_path_buf(), part, out, dtype, dim, count: 0, encoder: encoder.clone() })
    }

    /// Appends one descriptor.
    pub fn push(&mut self, row: &[f32]) -> anyhow::Result<()> {
        ensure!(row.len() == self.dim, "row has {} values, segment dim is {}", row.len(), self.dim);
        match self.dtype {
            Dtype::F32 => row.iter().try_for_each(|v| self.out.write_all(&v.to_le_bytes()))?,
            Dtype::F16 => row.iter().try_for_each(|v| self.out.write_all(&f16::from_f32(*v).to_le_bytes()))?,
        }
        self.count += 1;
        Ok(())
    }

    /// Writes the header, syncs, and renames the segment into place.
    pub fn finish(self) -> anyhow::Result<PathBuf> {
        let mut file = self.out.into_inner().map_err(|e| e.into_error())?;
        let header = header_bytes(self.dtype, self.dim, self.count, &self.encoder);
        use std::io::{Seek, SeekFrom};
        file.seek(SeekFrom::Start(0))?;
        file.write_all(&header)?;
        file.sync_all()?;
        crate::durable::publish(&self.part, &self.path)?;
        Ok(self.path)
    }
}

fn header_bytes(dtype: Dtype, dim: usize, count: u64, encoder: &EncoderId) -> [u8; HEADER_LEN] {
    let mut h = [0u8; HEADER_LEN];
    h[0..8].copy_from_slice(MAGIC);
    h[8..12].copy_from_slice(&VERSION.to_le_bytes());
    h[12..16].copy_from_slice(&dtype.code().to_le_bytes());
    h[16..20].copy_from_slice(&(dim as u32).to_le_bytes());
    h[20..24].copy_from_slice(&(encoder.0.len() as u32).to_le_bytes());
    h[24..32].copy_from_slice(&count.to_le_bytes());
    h[32..32 + encoder.0.len()].copy_from_slice(encoder.0.as_bytes());
    h
}

/// A sealed, memory-mapped segment.
#[derive(Debug)]
pub struct Segment {
    map: Mmap,
    dtype: Dtype,
    dim: usize,
    count: usize,
    encoder: EncoderId,
}

impl Segment {
    pub fn open(path: &Path) -> anyhow::Result<Self> {
        let file = File::open(path).with_context(|| format!("opening segment {}", path.display()))?;
        // SAFETY: sealed segments are never modified in place; they are replaced only by rename.
        let map = unsafe { Mmap::map(&file) }.with_context(|| format!("mapping {}", path.display()))?;
        Self::from_map(map).with_context(|| format!("reading segment {}", path.display()))
    }

    fn from_map(map: Mmap) -> anyhow::Result<Self> {
        ensure!(map.len() >= HEADER_LEN, "file is shorter than a segment header");
        ensure!(&map[0..8] == MAGIC, "not a panoloc segment (bad magic)");
        let u32_at = |o: usize| u32::from_le_bytes(map[o..o + 4].try_into().expect("4 bytes"));
        let version = u32_at(8);
        ensure!(version == VERSION, "segment format version {version}, expected {VERSION}");
        let dtype = Dtype::from_code(u32_at(12))?;
        let dim = u32_at(16) as usize;
        let id_len = u32_at(20) as usize;
        let count = u64::from_le_bytes(map[24..32].try_into().expect("8 bytes")) as usize;
        ensure!(dim > 0 && dim <= MAX_DIM && id_len <= MAX_ENCODER_ID, "corrupt segment header");
        let encoder = EncoderId(String::from_utf8(map[32..32 + id_len].to_vec()).context("encoder id is not UTF-8")?);
        let expected = count
            .checked_mul(dim * dtype.size())
            .and_then(|n| n.checked_add(HEADER_LEN))
            .context("segment size overflows")?;
        ensure!(map.len() == expected, "segment is {} bytes, its header implies {expected}", map.len());
        Ok(Self { map, dtype, dim, count, encoder })
    }

    pub fn len(&self) -> usize {
        self.count
    }

    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    pub fn dtype(&self) -> Dtype {
        self.dtype
    }

    pub fn encoder(&self) -> &EncoderId {
        &self.encoder
    }

    /// Bytes on disk (and mapped) per row.
    pub fn bytes_per_row(&self) -> usize {
        self.dim * self.dtype.size()
    }

    fn row_bytes(&self, row: usize) -> &[u8] {
        let start = HEADER_LEN + row * self.bytes_per_row();
        &self.map[start..start + self.bytes_per_row()]
    }

    /// Row `row` as f32 values.
    pub fn row(&self, row: usize) -> Vec<f32> {
        let bytes = self.row_bytes(row);
        match self.dtype {
            Dtype::F32 => bytes.chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes"))).collect(),
            Dtype::F16 => {
                bytes.chunks_exact(2).map(|b| f16::from_le_bytes(b.try_into().expect("2 bytes")).to_f32()).collect()
            }
        }
    }

    /// The dot product of row `row` with `query` (cosine similarity, as rows are unit vectors).
    pub fn dot(&self, row: usize, query: &[f32]) -> f32 {
        debug_assert_eq!(query.len(), self.dim);
        let bytes = self.row_bytes(row);
        match self.dtype {
            Dtype::F32 => {
                // SAFETY: f32 has no invalid bit patterns; `align_to` only yields the aligned middle.
                let (head, values, tail) = unsafe { bytes.align_to::<f32>() };
                if head.is_empty() && tail.is_empty() && cfg!(target_endian = "little") {
                    return dot(values, query);
                }
                bytes
                    .chunks_exact(4)
                    .zip(query)
                    .map(|(b, q)| f32::from_le_bytes(b.try_into().expect("4 bytes")) * q)
                    .sum()
            }
            Dtype::F16 => crate::kernels::half_dot::dot_f16(bytes, query),
        }
    }
}

/// The dot product of two equal-length vectors; cosine similarity for unit vectors.
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    // Eight independent partial sums let the compiler vectorise the loop.
    let mut acc = [0f32; 8];
    let (a_chunks, b_chunks) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = a_chunks.remainder().iter().zip(b_chunks.remainder()).map(|(x, y)| x * y).sum();
    for (x, y) in a_chunks.zip(b_chunks) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    acc.iter().sum::<f32>() + tail
}

impl Segment {
    /// The `k` rows most similar to `query`, best first, by brute force over every row.
    ///
    /// Refuses a query made by another encoder: its numbers would mean something else.
    #[cfg(test)]
    pub fn exact_top_k(&self, query: &crate::encoder::Descriptor, k: usize) -> anyhow::Result<Vec<(usize, f32)>> {
        self.encoder.ensure_same(&query.encoder)?;
        ensure!(query.values.len() == self.dim, "query has {} values, segment dim is {}", query.values.len(), self.dim);
        let mut scored: Vec<(usize, f32)> = (0..self.count).map(|row| (row, self.dot(row, &query.values))).collect();
        scored.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        scored.truncate(k);
        Ok(scored)
    }
}

#[cfg(test)]
mod tests {
    use std::fs;

    use super::*;
    use crate::encoder::Descriptor;

    fn id() -> EncoderId {
        EncoderId("mobilenetv2/mean/224x224/bilinear".into())
    }

    fn unit_rows(n: usize, dim: usize) -> Vec<Vec<f32>> {
        (0..n)
            .map(|i| {
                let v: Vec<f32> = (0..dim).map(|j| ((i * 31 + j * 17) % 23) as f32 - 11.0).collect();
                let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
                v.into_iter().map(|x| x / norm).collect()
            })
            .collect()
    }

    fn write(dir: &Path, rows: &[Vec<f32>], dtype: Dtype) -> PathBuf {
        let mut w = SegmentWriter::create(&dir.join("000001.seg"), &id(), rows[0].len(), dtype).unwrap();
        rows.iter().for_each(|r| w.push(r).unwrap());
        w.finish().unwrap()
    }

    /// Found by cargo-fuzz (`segment_reader`): an empty segment whose header declares 553 million
    /// dimensions matched its length, and a reader sized a 2 GiB query by it.
    #[test]
    fn an_empty_segment_of_an_absurd_dimension_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = write(dir.path(), &unit_rows(1, 8), Dtype::F32);
        let mut bytes = fs::read(&path).unwrap();
        bytes.truncate(HEADER_LEN);
        bytes[16..20].copy_from_slice(&0x2100_0008u32.to_le_bytes());
        bytes[24..32].copy_from_slice(&0u64.to_le_bytes());
        fs::write(&path, &bytes).unwrap();
        let Err(err) = Segment::open(&path) else { panic!("a 553-million-dimension segment was opened") };
        assert!(format!("{err:#}").contains("corrupt segment header"), "{err:#}");
        bytes[16..20].copy_from_slice(&(MAX_DIM as u32).to_le_bytes());
        fs::write(&path, &bytes).unwrap();
        assert_eq!(Segment::open(&path).unwrap().dim(), MAX_DIM, "the bound itself is a valid header");
    }

    #[test]
    fn rows_round_trip_exactly_in_f32_and_closely_in_f16() {
        let dir = tempfile::tempdir().unwrap();
        let rows = unit_rows(10, 48);
        let seg = Segment::open(&write(dir.path(), &rows, Dtype::F32)).unwrap();
        assert_eq!((seg.len(), seg.dim(), seg.encoder()), (10, 48, &id()));
        assert_eq!(seg.row(7), rows[7]);
        let self_dot = seg.dot(3, &rows[3]);
        assert!((self_dot - 1.0).abs() < 1e-5);

        let dir16 = tempfile::tempdir().unwrap();
        let seg16 = Segment::open(&write(dir16.path(), &rows, Dtype::F16)).unwrap();
        assert_eq!(seg16.bytes_per_row(), 96);
        for (a, b) in seg16.row(7).iter().zip(&rows[7]) {
            assert!((a - b).abs() < 1e-3);
        }
    }

    #[test]
    fn exact_search_ranks_rows_and_refuses_other_encoders() {
        let dir = tempfile::tempdir().unwrap();
        let rows = unit_rows(20, 16);
        let seg = Segment::open(&write(dir.path(), &rows, Dtype::F16)).unwrap();
        let query = Descriptor { encoder: id(), values: rows[13].clone() };
        let top = seg.exact_top_k(&query, 3).unwrap();
        assert_eq!(top.len(), 3);
        assert_eq!(top[0].0, 13, "a row is its own best match");
        assert!(top[0].1 >= top[1].1 && top[1].1 >= top[2].1, "best first: {top:?}");
        let foreign = Descriptor { encoder: EncoderId("dinov2-s14.b8/gem/224x224/bilinear".into()), ..query };
        assert!(seg.exact_top_k(&foreign, 3).unwrap_err().to_string().contains("cannot be compared"));
    }

    #[test]
    fn an_unfinished_segment_is_invisible_and_damage_is_detected() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("000002.seg");
        let mut w = SegmentWriter::create(&path, &id(), 4, Dtype::F32).unwrap();
        w.push(&[1.0, 0.0, 0.0, 0.0]).unwrap();
        drop(w);
        assert!(!path.exists(), "nothing is published before finish()");

        let good = write(dir.path(), &unit_rows(3, 4), Dtype::F32);
        let bytes = fs::read(&good).unwrap();
        fs::write(&good, &bytes[..bytes.len() - 1]).unwrap();
        assert!(Segment::open(&good).unwrap_err().to_string().contains("reading segment"));
        fs::write(&good, b"garbage").unwrap();
        assert!(Segment::open(&good).is_err());
        assert!(SegmentWriter::create(&path, &id(), 4, Dtype::F32).unwrap().push(&[1.0]).is_err());
    }
}
