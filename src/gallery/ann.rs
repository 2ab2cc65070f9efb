//! An HNSW graph (hnsw_rs) over one sealed segment's rows, dumped next to it and reloaded at start.
//!
//! Rows are unit vectors and the distance is `1 - dot`, so similarity is `1 - distance`. hnsw_rs
//! cannot delete: tombstoned rows stay in the graph and the search layer filters them out until
//! compaction rebuilds the segment.
//!
//! A graph keeps int8 codes of the rows ([`Quantizer`], fitted per segment) rather than a second
//! f32 copy: a quarter of the bytes on disk and in the page cache. Its similarities are
//! approximate, which is why search re-scores the candidates on the segment's own rows. Graphs
//! dumped before the codes existed keep f32 vectors (no scales file) and still load.

use std::fs;
use std::mem::ManuallyDrop;
use std::path::Path;
use std::ptr::NonNull;

use anyhow::{Context, bail};
use hnsw_rs::api::AnnT;
use hnsw_rs::hnswio::{HnswIo, ReloadOptions};
use hnsw_rs::prelude::{DistDot, Hnsw};

use super::quant::{QuantDot, Quantizer};
use crate::durable;

/// The basename hnsw_rs gives the dump's two files (`ann.hnsw.graph`, `ann.hnsw.data`).
const BASENAME: &str = "ann";
/// The quantiser's scales, next to the dump; its absence marks an f32 graph.
const SCALES: &str = "ann.q8scales";
/// hnsw_rs's (private) `NB_LAYER_MAX`: it refuses to dump a graph built with any other layer count.
const HNSW_LAYERS: usize = 16;

/// What the graph's distance work runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GraphCodes {
    /// A full f32 copy of every row (the format before int8 codes).
    F32,
    /// Int8 codes with a per-dimension scale.
    Int8,
}

/// Graph construction settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AnnParams {
    /// Links per node and layer (hnsw_rs exits the process above 256).
    pub max_connections: usize,
    pub ef_construction: usize,
    pub codes: GraphCodes,
}

impl Default for AnnParams {
    fn default() -> Self {
        Self { max_connections: 16, ef_construction: 200, codes: GraphCodes::Int8 }
    }
}

/// The graph, over whichever vectors it keeps.
enum Graph {
    F32(Hnsw<'static, f32, DistDot>),
    Int8 { hnsw: Hnsw<'static, i8, QuantDot>, quantizer: Quantizer },
}

/// A searchable graph. A reloaded graph reads its vectors from the dump's mmapped data file.
pub struct AnnIndex {
    // Declared before `loader`, and dropped by hand first: a reloaded graph borrows its loader.
    graph: ManuallyDrop<Graph>,
    loader: Option<NonNull<HnswIo>>,
}

// SAFETY: the loader is owned (boxed, never shared outside this struct) and only read through the
// graph, which is itself Send + Sync; `HnswIo` holds paths, options and a read-only mmap.
unsafe impl Send for AnnIndex {}
unsafe impl Sync for AnnIndex {}

impl AnnIndex {
    /// Builds a graph over `rows` (unit vectors), row i getting id i, inserting on the rayon pool.
    pub fn build(rows: &[&[f32]], params: AnnParams) -> anyhow::Result<Self> {
        if params.max_connections == 0 || params.max_connections > 256 {
            bail!("HNSW max connections must be in 1..=256, got {}", params.max_connections);
        }
        let (m, n, ef) = (params.max_connections, rows.len(), params.ef_construction);
        let graph = match params.codes {
            GraphCodes::F32 => {
                let mut hnsw = Hnsw::new(m, n, HNSW_LAYERS, ef, DistDot);
                let data: Vec<(&[f32], usize)> = rows.iter().enumerate().map(|(i, r)| (*r, i)).collect();
                hnsw.parallel_insert_slice(&data);
                hnsw.set_searching_mode(true);
                Graph::F32(hnsw)
            }
            GraphCodes::Int8 => {
                let quantizer = Quantizer::fit(rows)?;
                let codes: Vec<Vec<i8>> = rows.iter().map(|r| quantizer.encode(r)).collect();
                let mut hnsw = Hnsw::new(m, n, HNSW_LAYERS, ef, quantizer.distance());
                let data: Vec<(&[i8], usize)> = codes.iter().enumerate().map(|(i, c)| (c.as_slice(), i)).collect();
                hnsw.parallel_insert_slice(&data);
                hnsw.set_searching_mode(true);
                Graph::Int8 { hnsw, quantizer }
            }
        };
        Ok(Self { graph: ManuallyDrop::new(graph), loader: None })
    }

    /// Writes the graph to directory `dir` atomically (a `.part` directory, synced, renamed).
    pub fn dump(&self, dir: &Path) -> anyhow::Result<()> {
        let part = durable::part_path(dir);
        if part.exists() {
            fs::remove_dir_all(&part).with_context(|| format!("removing stale {}", part.display()))?;
        }
        fs::create_dir_all(&part).with_context(|| format!("creating {}", part.display()))?;
        let name = match &*self.graph {
            Graph::F32(hnsw) => hnsw.file_dump(&part, BASENAME),
            Graph::Int8 { hnsw, quantizer } => {
                quantizer.write(&part.join(SCALES))?;
                hnsw.file_dump(&part, BASENAME)
            }
        }
        .context("dumping the HNSW graph")?;
        if name != BASENAME {
            bail!("hnsw_rs dumped under {name:?}, expected {BASENAME:?}");
        }
        for entry in fs::read_dir(&part)? {
            fs::File::open(entry?.path())?.sync_all()?;
        }
        durable::sync_dir(&part)?;
        durable::publish(&part, dir)
    }

    /// Reloads a graph dumped by [`AnnIndex::dump`], mapping its vectors rather than reading them.
    pub fn load(dir: &Path) -> anyhow::Result<Self> {
        for suffix in ["hnsw.graph", "hnsw.data"] {
            let file = dir.join(format!("{BASENAME}.{suffix}"));
            if !file.is_file() {
                bail!("HNSW dump {} is missing", file.display());
            }
        }
        let scales = dir.join(SCALES);
        let quantizer = if scales.exists() { Some(Quantizer::read(&scales)?) } else { None };
        let loader = Box::new(HnswIo::new_with_options(dir, BASENAME, ReloadOptions::default().set_mmap(true)));
        let loader = NonNull::from(Box::leak(loader));
        // SAFETY: the loader lives on the heap until `drop`, which drops the graph first, so the
        // graph's borrow of it never dangles; nothing else touches the loader meanwhile.
        // hnsw_rs's loader panics on much of what a damaged dump holds (its checksum is checked
        // before this, at start-up); a panic is an error here, and the loader is leaked.
        let loaded = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| unsafe {
            let io = &mut *loader.as_ptr();
            match quantizer {
                None => io.load_hnsw::<f32, DistDot>().map(Graph::F32),
                Some(quantizer) => io.load_hnsw::<i8, QuantDot>().and_then(|hnsw| {
                    hnsw.get_distance().bind(&quantizer)?;
                    Ok(Graph::Int8 { hnsw, quantizer })
                }),
            }
        }));
        let Ok(loaded) = loaded else {
            bail!("reloading HNSW graph {}: the dump is damaged (hnsw_rs panicked)", dir.display());
        };
        match loaded {
            Ok(mut graph) => {
                match &mut graph {
                    Graph::F32(hnsw) => hnsw.set_searching_mode(true),
                    Graph::Int8 { hnsw, .. } => hnsw.set_searching_mode(true),
                }
                Ok(Self { graph: ManuallyDrop::new(graph), loader: Some(loader) })
            }
            Err(err) => {
                // SAFETY: the failed load left no borrow of the loader behind.
                drop(unsafe { Box::from_raw(loader.as_ptr()) });
                Err(err).with_context(|| format!("reloading HNSW graph {}", dir.display()))
            }
        }
    }

    /// The sha256 over a dump's files, in a fixed order, each preceded by its length (so bytes
    /// moved from one file to the other change it too). The scales file, where there is one, comes
    /// last, so an f32 graph's checksum is what it was before scales existed.
    pub fn sha256(dir: &Path) -> anyhow::Result<String> {
        use std::io::{BufReader, Read};
        let mut parts: Vec<Box<dyn Read>> = Vec::new();
        let scales = dir.join(SCALES);
        let mut files = vec![dir.join(format!("{BASENAME}.hnsw.graph")), dir.join(format!("{BASENAME}.hnsw.data"))];
        if scales.exists() {
            files.push(scales);
        }
        for path in files {
            let file = fs::File::open(&path).with_context(|| format!("opening {}", path.display()))?;
            let len = file.metadata()?.len();
            parts.push(Box::new(std::io::Cursor::new(len.to_le_bytes())));
            parts.push(Box::new(BufReader::new(file)));
        }
        let all = parts.into_iter().reduce(|a, b| Box::new(a.chain(b))).expect("two files");
        crate::sha256::hex(all).with_context(|| format!("reading HNSW graph {}", dir.display()))
    }

    pub fn len(&self) -> usize {
        match &*self.graph {
            Graph::F32(hnsw) => hnsw.get_nb_point(),
            Graph::Int8 { hnsw, .. } => hnsw.get_nb_point(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// What the graph's distance work runs on.
    #[cfg(test)]
    pub fn codes(&self) -> GraphCodes {
        match &*self.graph {
            Graph::F32(_) => GraphCodes::F32,
            Graph::Int8 { .. } => GraphCodes::Int8,
        }
    }

    /// The `k` nearest rows to `query` with search breadth `ef`, as (row, similarity), best first.
    /// On int8 codes the similarity is approximate.
    pub fn search(&self, query: &[f32], k: usize, ef: usize) -> Vec<(u32, f32)> {
        if self.is_empty() || k == 0 {
            return Vec::new();
        }
        let found = match &*self.graph {
            Graph::F32(hnsw) => hnsw.search(query, k, ef.max(k)),
            Graph::Int8 { hnsw, quantizer } => hnsw.search(&quantizer.encode(query), k, ef.max(k)),
        };
        found.into_iter().map(|n| (n.d_id as u32, 1.0 - n.distance)).collect()
    }
}

impl Drop for AnnIndex {
    fn drop(&mut self) {
        // SAFETY: dropped exactly once, here, before the loader it may borrow.
        unsafe { ManuallyDrop::drop(&mut self.graph) };
        if let Some(loader) = self.loader.take() {
            // SAFETY: created by Box::leak in `load`; the graph borrowing it is gone.
            drop(unsafe { Box::from_raw(loader.as_ptr()) });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit_rows(n: usize, dim: usize, seed: u64) -> Vec<Vec<f32>> {
        let mut state = seed;
        let mut next = move || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((state >> 33) as f32 / (1u64 << 31) as f32) - 0.5
        };
        (0..n)
            .map(|_| {
                let v: Vec<f32> = (0..dim).map(|_| next()).collect();
                let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
                v.into_iter().map(|x| x / norm).collect()
            })
            .collect()
    }

    #[test]
    fn a_dumped_graph_reloads_and_answers_the_same() {
        let rows = unit_rows(500, 32, 7);
        let refs: Vec<&[f32]> = rows.iter().map(|r| r.as_slice()).collect();
        for codes in [GraphCodes::F32, GraphCodes::Int8] {
            let built = AnnIndex::build(&refs, AnnParams { codes, ..AnnParams::default() }).unwrap();
            let dir = tempfile::tempdir().unwrap();
            let path = dir.path().join("seg-1.ann");
            built.dump(&path).unwrap();
            assert!(!durable::part_path(&path).exists());
            assert_eq!(path.join(SCALES).exists(), codes == GraphCodes::Int8);
            let loaded = AnnIndex::load(&path).unwrap();
            assert_eq!((loaded.len(), loaded.codes()), (500, codes));
            for (i, q) in rows.iter().enumerate().step_by(25) {
                let a = built.search(q, 5, 64);
                let b = loaded.search(q, 5, 64);
                assert_eq!(a[0].0 as usize, i, "a row is its own nearest neighbour ({codes:?})");
                assert!((a[0].1 - 1.0).abs() < 0.02, "{codes:?}: self-similarity {}", a[0].1);
                assert_eq!(a.iter().map(|x| x.0).collect::<Vec<_>>(), b.iter().map(|x| x.0).collect::<Vec<_>>());
            }
        }
    }

    /// Recall@10 of the int8 graph's own answers (before any re-score) against brute force on
    /// the f32 rows, on clustered vectors like a real gallery's: near neighbours that differ by
    /// little, which is where coarse codes would lose the order.
    #[test]
    fn the_int8_graph_finds_the_exact_top_10() {
        use crate::eval::synthetic::ClusteredVectors;
        let mut vectors = ClusteredVectors::new(3, 96, 40);
        let rows: Vec<Vec<f32>> = (0..250).flat_map(|_| vectors.panorama(16)).collect();
        let refs: Vec<&[f32]> = rows.iter().map(|r| r.as_slice()).collect();
        let ann = AnnIndex::build(&refs, AnnParams::default()).unwrap();
        assert_eq!(ann.codes(), GraphCodes::Int8);
        let (mut found, mut wanted) = (0, 0);
        for i in (0..rows.len()).step_by(40) {
            let query = vectors.noisy(&rows[i]);
            let mut exact: Vec<(usize, f32)> =
                rows.iter().enumerate().map(|(r, row)| (r, super::super::segment::dot(row, &query))).collect();
            exact.sort_by(|a, b| b.1.total_cmp(&a.1));
            let truth: std::collections::HashSet<u32> = exact[..10].iter().map(|e| e.0 as u32).collect();
            found += ann.search(&query, 10, 200).iter().filter(|(row, _)| truth.contains(row)).count();
            wanted += 10;
        }
        let recall = found as f64 / wanted as f64;
        assert!(recall >= 0.9, "int8 graph recall@10 {recall:.3} against exact search");
    }

    #[test]
    fn a_missing_dump_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        assert!(AnnIndex::load(&dir.path().join("nothing")).is_err());
    }
}
