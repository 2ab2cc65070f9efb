//! A segment's HNSW graph: built by [`super::hnsw`], kept and searched as a [`FlatGraph`] file
//! that is mapped at start (`super::graph`), next to the segment.
//!
//! Rows are unit vectors and similarity is their dot. A graph is never edited: tombstoned rows stay
//! in it and the search layer filters them out until compaction rebuilds the segment.
//!
//! The graph walks either on int8 codes of the rows ([`Quantizer`], fitted per segment, a quarter
//! of f32's bytes) or on the segment's own rows (no second copy at all, the choice for f16 rows).
//! Either way search re-scores the candidates on the segment's rows. Galleries sealed before the
//! flat format keep hnsw_rs dumps (`ann.hnsw.graph`, `ann.hnsw.data`): they still load, through
//! hnsw_rs's reloader and a conversion in memory (as slow to open as before), until a merge or
//! compaction writes their segment again.

use std::fs;
use std::path::Path;

use anyhow::{Context, bail, ensure};
use hnsw_rs::hnswio::{HnswIo, ReloadOptions};
use hnsw_rs::prelude::{DistDot, Distance, Hnsw};

use super::checksum;
use super::graph::{FlatGraph, Links, Scorer};
use super::hnsw::{self, NodeDistance};
use super::quant::{QuantDot, Quantizer};
use super::segment::Segment;
use crate::durable;

/// The flat graph's file in a graph directory.
const FLAT: &str = "graph.flat";
/// The basename hnsw_rs gave a legacy dump's two files (`ann.hnsw.graph`, `ann.hnsw.data`).
const BASENAME: &str = "ann";
/// A legacy int8 dump's scales; its absence marked an f32 dump.
const SCALES: &str = "ann.q8scales";
/// hnsw_rs's (private) `NB_LAYER_MAX`: it refuses to dump a graph built with any other layer count.
#[cfg(test)]
const HNSW_LAYERS: usize = 16;

/// What a graph's search runs its distances on. Its links are chosen on int8 codes either way.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GraphCodes {
    /// The segment's own rows: no copy in the graph file.
    Rows,
    /// Int8 codes with a per-dimension scale, in the graph file.
    Int8,
}

/// Candidates kept per insertion by default: the breadth every benchmark in docs/BENCHMARKS.md used.
pub const DEFAULT_EF_CONSTRUCTION: usize = 200;

/// Graph construction settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AnnParams {
    /// Links per node and upper layer, twice that on layer 0 (at most 256, as hnsw_rs allowed).
    pub max_connections: usize,
    pub ef_construction: usize,
    pub codes: GraphCodes,
}

impl Default for AnnParams {
    fn default() -> Self {
        Self { max_connections: 16, ef_construction: DEFAULT_EF_CONSTRUCTION, codes: GraphCodes::Int8 }
    }
}

/// A searchable graph over one segment's rows.
pub struct AnnIndex {
    graph: FlatGraph,
}

impl AnnIndex {
    /// Builds a graph over `rows` (unit vectors), row i getting node i, inserting on the rayon pool.
    pub fn build(rows: &[&[f32]], params: AnnParams) -> anyhow::Result<Self> {
        if params.max_connections == 0 || params.max_connections > 256 {
            bail!("HNSW max connections must be in 1..=256, got {}", params.max_connections);
        }
        ensure!(!rows.is_empty(), "a graph needs rows");
        ensure!(rows.len() < u32::MAX as usize, "{} rows are more than a graph numbers", rows.len());
        let (m, n, ef) = (params.max_connections, rows.len(), params.ef_construction);
        // Links are chosen on int8 codes in both modes: a quarter of the bytes of f32 rows to read per
        // distance (500,000 rows of 384-d: about 7,000 inserts a second instead of 3,600). A graph
        // that walks on the rows then leaves the codes out of its file.
        let (quantizer, codes) = int8_codes(rows)?;
        let distance = CodeDistance { dist: quantizer.distance(), codes: &codes, dim: quantizer.dim() };
        let links = hnsw::build(n, m, ef, &distance);
        let stored = match params.codes {
            GraphCodes::Rows => None,
            GraphCodes::Int8 => Some((&quantizer, codes.as_slice())),
        };
        let bytes = FlatGraph::encode(&links, stored)?;
        Ok(Self { graph: FlatGraph::from_bytes(bytes)? })
    }

    /// Writes the graph to directory `dir` atomically (a `.part` directory, synced, renamed).
    pub fn dump(&self, dir: &Path) -> anyhow::Result<()> {
        let part = durable::part_path(dir);
        if part.exists() {
            fs::remove_dir_all(&part).with_context(|| format!("removing stale {}", part.display()))?;
        }
        fs::create_dir_all(&part).with_context(|| format!("creating {}", part.display()))?;
        let file = part.join(FLAT);
        fs::write(&file, self.graph.bytes()).with_context(|| format!("writing {}", file.display()))?;
        fs::File::open(&file)?.sync_all()?;
        durable::sync_dir(&part)?;
        durable::publish(&part, dir)
    }

    /// Opens a graph written by [`AnnIndex::dump`] (mapped), or a legacy hnsw_rs dump (reloaded).
    pub fn load(dir: &Path) -> anyhow::Result<Self> {
        if is_legacy(dir) {
            return load_legacy(dir);
        }
        Ok(Self { graph: FlatGraph::open(&dir.join(FLAT))? })
    }

    /// Whether `dir` holds a dump in hnsw_rs's format, from before the flat graph.
    #[cfg(test)]
    pub fn is_legacy(dir: &Path) -> bool {
        is_legacy(dir)
    }

    /// The checksum of a graph directory, as a new record: its graph file's ([`super::checksum`]).
    pub fn checksum(dir: &Path) -> anyhow::Result<String> {
        checksum::of_file(&dir.join(FLAT))
    }

    /// The directory's checksum in the algorithm of `recorded`, to compare with it: a bare sha256
    /// record is a legacy dump's (see [`AnnIndex::legacy_sha256`]), any other its graph file's.
    pub fn checksum_as(dir: &Path, recorded: &str) -> anyhow::Result<String> {
        if checksum::is_sha256(recorded) {
            Self::legacy_sha256(dir)
        } else {
            checksum::of_file_as(&dir.join(FLAT), recorded)
        }
    }

    /// The sha256 recorded for legacy dumps: over the dump's files in a fixed order, each preceded
    /// by its length (so bytes moved from one file to the other change it too), the scales file,
    /// where there is one, last.
    pub fn legacy_sha256(dir: &Path) -> anyhow::Result<String> {
        use std::io::{BufReader, Read};
        let mut files = vec![dir.join(format!("{BASENAME}.hnsw.graph")), dir.join(format!("{BASENAME}.hnsw.data"))];
        if dir.join(SCALES).exists() {
            files.push(dir.join(SCALES));
        }
        let mut parts: Vec<Box<dyn Read>> = Vec::new();
        for path in files {
            let file = fs::File::open(&path).with_context(|| format!("opening {}", path.display()))?;
            let len = file.metadata()?.len();
            parts.push(Box::new(std::io::Cursor::new(len.to_le_bytes())));
            parts.push(Box::new(BufReader::new(file)));
        }
        let all = parts.into_iter().reduce(|a, b| Box::new(a.chain(b))).expect("one file at least");
        crate::sha256::hex(all).with_context(|| format!("reading HNSW graph {}", dir.display()))
    }

    pub fn len(&self) -> usize {
        self.graph.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// What the graph's distance work runs on.
    pub fn codes(&self) -> GraphCodes {
        if self.graph.has_codes() { GraphCodes::Int8 } else { GraphCodes::Rows }
    }

    /// Whether this graph can serve `rows`: as many nodes, and codes (if any) of their length.
    pub fn check_fits(&self, rows: &Segment) -> anyhow::Result<()> {
        ensure!(self.len() == rows.len(), "{} nodes for {} rows", self.len(), rows.len());
        if self.graph.has_codes() {
            ensure!(
                self.graph.code_dim() == rows.dim(),
                "codes of {} values for rows of {}",
                self.graph.code_dim(),
                rows.dim()
            );
        }
        Ok(())
    }

    /// The `k` nearest rows of `rows` (this graph's segment) to `query` with search breadth
    /// `ef`, as (row, similarity), best first. On int8 codes the similarity is approximate.
    pub fn search(&self, query: &[f32], k: usize, ef: usize, rows: &Segment) -> Vec<(u32, f32)> {
        if self.is_empty() || k == 0 {
            return Vec::new();
        }
        match self.codes() {
            GraphCodes::Int8 => self.graph.search(query, k, ef, Scorer::Codes),
            GraphCodes::Rows => {
                let score = |row: u32| rows.dot(row as usize, query);
                self.graph.search(query, k, ef, Scorer::Rows(&score))
            }
        }
    }
}

/// Writes an hnsw_rs dump over int8 codes of `rows` into `dir`, as galleries sealed before the
/// flat graph hold them; the graph and its quantiser are handed back to compare with.
#[cfg(test)]
pub(super) fn write_legacy_dump(rows: &[&[f32]], dir: &Path) -> (Hnsw<'static, i8, QuantDot>, Quantizer) {
    use hnsw_rs::api::AnnT;
    let defaults = AnnParams::default();
    let (hnsw, quantizer, _) = int8_hnsw(rows, defaults.max_connections, defaults.ef_construction).unwrap();
    fs::create_dir_all(dir).unwrap();
    quantizer.write(&dir.join(SCALES)).unwrap();
    hnsw.file_dump(dir, BASENAME).unwrap();
    (hnsw, quantizer)
}

/// A quantiser fitted to `rows` and their int8 codes, row-major.
fn int8_codes(rows: &[&[f32]]) -> anyhow::Result<(Quantizer, Vec<i8>)> {
    let quantizer = Quantizer::fit(rows)?;
    let codes = rows.iter().flat_map(|r| quantizer.encode(r)).collect();
    Ok((quantizer, codes))
}

/// The int8 codes' distance ([`QuantDot`]) between two rows: the build's.
struct CodeDistance<'a> {
    dist: QuantDot,
    /// Row-major, `dim` a row.
    codes: &'a [i8],
    dim: usize,
}

impl CodeDistance<'_> {
    fn code(&self, node: u32) -> &[i8] {
        let at = node as usize * self.dim;
        &self.codes[at..at + self.dim]
    }
}

impl NodeDistance for CodeDistance<'_> {
    fn distance(&self, a: u32, b: u32) -> f32 {
        self.dist.eval(self.code(a), self.code(b))
    }

    fn prefetch(&self, node: u32) {
        hnsw::prefetch(self.code(node));
    }
}

/// hnsw_rs's graph over int8 codes, the quantiser fitted to the rows, and the codes.
#[cfg(test)]
type Int8Build = (Hnsw<'static, i8, QuantDot>, Quantizer, Vec<Vec<i8>>);

/// hnsw_rs's graph over int8 codes of `rows` (quantiser fitted to them), as legacy dumps were built.
#[cfg(test)]
fn int8_hnsw(rows: &[&[f32]], max_connections: usize, ef_construction: usize) -> anyhow::Result<Int8Build> {
    let quantizer = Quantizer::fit(rows)?;
    let codes: Vec<Vec<i8>> = rows.iter().map(|r| quantizer.encode(r)).collect();
    let hnsw = Hnsw::new(max_connections, rows.len(), HNSW_LAYERS, ef_construction, quantizer.distance());
    let data: Vec<(&[i8], usize)> = codes.iter().enumerate().map(|(i, c)| (c.as_slice(), i)).collect();
    hnsw.parallel_insert_slice(&data);
    Ok((hnsw, quantizer, codes))
}

fn is_legacy(dir: &Path) -> bool {
    !dir.join(FLAT).exists() && dir.join(format!("{BASENAME}.hnsw.graph")).exists()
}

/// hnsw_rs's links per node (row order) and, where asked, each node's vector.
fn export<T: Clone + Send + Sync, D: Distance<T> + Send + Sync>(
    hnsw: &Hnsw<'_, T, D>,
    with_vectors: bool,
) -> anyhow::Result<(Links, Vec<Vec<T>>)> {
    let n = hnsw.get_nb_point();
    let indexation = hnsw.get_point_indexation();
    let top = indexation.get_max_level_observed() as usize;
    let mut per_node: Vec<Vec<Vec<u32>>> = vec![Vec::new(); n];
    let mut vectors: Vec<Vec<T>> = if with_vectors { vec![Vec::new(); n] } else { Vec::new() };
    let mut entry = None;
    for point in indexation {
        let row = point.get_origin_id();
        ensure!(row < n && per_node[row].is_empty(), "the graph holds node {row} twice or past its {n} rows");
        let level = point.get_point_id().0 as usize;
        let mut hood = point.get_neighborhood_id();
        hood.resize(level + 1, Vec::new());
        hood.truncate(level + 1);
        per_node[row] = hood.into_iter().map(|l| l.into_iter().map(|nb| nb.d_id as u32).collect()).collect();
        if with_vectors {
            vectors[row] = point.get_v().to_vec();
        }
        if level == top && entry.is_none() {
            entry = Some(row as u32);
        }
    }
    ensure!(per_node.iter().all(|l| !l.is_empty()), "the graph lacks some of its {n} rows");
    let entry = entry.context("the graph has no entry node")?;
    Ok((Links { per_node, entry }, vectors))
}

/// Reloads a legacy hnsw_rs dump and turns it into a flat graph in memory. hnsw_rs's loader
/// panics on much of what a damaged dump holds (its checksum is checked before this, at start-up);
/// a panic is an error here.
fn load_legacy(dir: &Path) -> anyhow::Result<AnnIndex> {
    for suffix in ["hnsw.graph", "hnsw.data"] {
        let file = dir.join(format!("{BASENAME}.{suffix}"));
        if !file.is_file() {
            bail!("HNSW dump {} is missing", file.display());
        }
    }
    let scales = dir.join(SCALES);
    let quantizer = if scales.exists() { Some(Quantizer::read(&scales)?) } else { None };
    // The reloaded graph borrows its loader: leaked while it lives, the loader is freed after it.
    let loader: &'static mut HnswIo =
        Box::leak(Box::new(HnswIo::new_with_options(dir, BASENAME, ReloadOptions::default().set_mmap(true))));
    let loader_ptr: *mut HnswIo = loader;
    let converted = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| -> anyhow::Result<Vec<u8>> {
        match &quantizer {
            None => {
                let hnsw = loader.load_hnsw::<f32, DistDot>()?;
                let (links, vectors) = export(&hnsw, true)?;
                let refs: Vec<&[f32]> = vectors.iter().map(Vec::as_slice).collect();
                let (fitted, codes) = int8_codes(&refs)?;
                FlatGraph::encode(&links, Some((&fitted, &codes)))
            }
            Some(quantizer) => {
                let hnsw = loader.load_hnsw::<i8, QuantDot>()?;
                hnsw.get_distance().bind(quantizer)?;
                let (links, codes) = export(&hnsw, true)?;
                FlatGraph::encode(&links, Some((quantizer, &codes.concat())))
            }
        }
    }));
    let Ok(converted) = converted else {
        // The loader stays leaked: what hnsw_rs left behind in its panic may still point into it.
        bail!("reloading HNSW graph {}: the dump is damaged (hnsw_rs panicked)", dir.display());
    };
    // SAFETY: the graph that borrowed the loader was dropped at the end of the closure; nothing
    // else holds the loader.
    drop(unsafe { Box::from_raw(loader_ptr) });
    let bytes = converted.with_context(|| format!("reloading HNSW graph {}", dir.display()))?;
    Ok(AnnIndex { graph: FlatGraph::from_bytes(bytes)? })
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

    fn segment_of(dir: &Path, rows: &[Vec<f32>]) -> Segment {
        use super::super::segment::{Dtype, SegmentWriter};
        let id = crate::encoder::EncoderId("mobilenetv2/mean/224x224/bilinear".into());
        let mut w = SegmentWriter::create(&dir.join("seg.seg"), &id, rows[0].len(), Dtype::F32).unwrap();
        rows.iter().for_each(|r| w.push(r).unwrap());
        Segment::open(&w.finish().unwrap()).unwrap()
    }

    #[test]
    fn a_dumped_graph_reloads_and_answers_the_same() {
        let rows = unit_rows(500, 32, 7);
        let refs: Vec<&[f32]> = rows.iter().map(|r| r.as_slice()).collect();
        let dir = tempfile::tempdir().unwrap();
        let segment = segment_of(dir.path(), &rows);
        for codes in [GraphCodes::Rows, GraphCodes::Int8] {
            let built = AnnIndex::build(&refs, AnnParams { codes, ..AnnParams::default() }).unwrap();
            let path = dir.path().join(format!("seg-1-{codes:?}.ann"));
            built.dump(&path).unwrap();
            assert!(!durable::part_path(&path).exists());
            let loaded = AnnIndex::load(&path).unwrap();
            assert_eq!((loaded.len(), loaded.codes()), (500, codes));
            loaded.check_fits(&segment).unwrap();
            for (i, q) in rows.iter().enumerate().step_by(25) {
                let a = built.search(q, 5, 64, &segment);
                let b = loaded.search(q, 5, 64, &segment);
                assert_eq!(a[0].0 as usize, i, "a row is its own nearest neighbour ({codes:?})");
                assert!((a[0].1 - 1.0).abs() < 0.02, "{codes:?}: self-similarity {}", a[0].1);
                assert_eq!(a, b);
            }
        }
    }

    /// Every 20th row finds itself first through `loaded`, and its top 10 shares at least 190 of
    /// 200 neighbours with hnsw_rs's own search of the same dump.
    fn assert_agrees_with_hnsw_rs(
        loaded: &AnnIndex,
        rows: &[Vec<f32>],
        segment: &Segment,
        hnsw_search: impl Fn(&[f32]) -> Vec<hnsw_rs::prelude::Neighbour>,
    ) {
        let mut agree = 0;
        for (i, q) in rows.iter().enumerate().step_by(20) {
            let ours: Vec<u32> = loaded.search(q, 10, 100, segment).iter().map(|f| f.0).collect();
            let theirs: Vec<u32> = hnsw_search(q).iter().map(|n| n.d_id as u32).collect();
            assert_eq!(ours[0] as usize, i);
            agree += ours.iter().filter(|r| theirs.contains(r)).count();
        }
        assert!(agree >= 190, "{agree} of 200 neighbours agree with hnsw_rs's search");
    }

    /// A dump in hnsw_rs's own format (galleries sealed before the flat graph) loads, answers as
    /// hnsw_rs itself does, and dumped again (flat) reads back the same.
    #[test]
    fn a_legacy_hnsw_rs_dump_loads_and_dumps_flat() {
        let rows = unit_rows(400, 32, 9);
        let refs: Vec<&[f32]> = rows.iter().map(|r| r.as_slice()).collect();
        let dir = tempfile::tempdir().unwrap();
        let segment = segment_of(dir.path(), &rows);
        let path = dir.path().join("legacy.ann");
        let (hnsw, quantizer) = write_legacy_dump(&refs, &path);
        assert!(AnnIndex::is_legacy(&path));
        let before = AnnIndex::legacy_sha256(&path).unwrap();
        let legacy = AnnIndex::load(&path).unwrap();
        assert_eq!((legacy.len(), legacy.codes()), (400, GraphCodes::Int8));
        assert_agrees_with_hnsw_rs(&legacy, &rows, &segment, |q| hnsw.search(&quantizer.encode(q), 10, 100));
        assert_eq!(AnnIndex::checksum_as(&path, &before).unwrap(), before, "loading changes nothing on disk");
        let flat = dir.path().join("flat.ann");
        legacy.dump(&flat).unwrap();
        assert!(!AnnIndex::is_legacy(&flat));
        let upgraded = AnnIndex::load(&flat).unwrap();
        for q in rows.iter().step_by(50) {
            assert_eq!(upgraded.search(q, 10, 100, &segment), legacy.search(q, 10, 100, &segment));
        }
    }

    /// Galleries sealed before int8 codes dumped hnsw_rs graphs over the f32 rows, with no scales
    /// file: they load as an int8 flat graph (codes fitted to the dumped vectors), answer as
    /// hnsw_rs did, and stay untouched on disk.
    #[test]
    fn a_legacy_f32_hnsw_rs_dump_loads_as_int8_codes() {
        use hnsw_rs::api::AnnT;
        let rows = unit_rows(400, 32, 11);
        let dir = tempfile::tempdir().unwrap();
        let segment = segment_of(dir.path(), &rows);
        let path = dir.path().join("legacy-f32.ann");
        let defaults = AnnParams::default();
        let hnsw = Hnsw::<f32, DistDot>::new(defaults.max_connections, rows.len(), HNSW_LAYERS, 100, DistDot);
        let data: Vec<(&[f32], usize)> = rows.iter().enumerate().map(|(i, r)| (r.as_slice(), i)).collect();
        hnsw.parallel_insert_slice(&data);
        fs::create_dir_all(&path).unwrap();
        hnsw.file_dump(&path, BASENAME).unwrap();
        assert!(AnnIndex::is_legacy(&path) && !path.join(SCALES).exists());
        let before = AnnIndex::legacy_sha256(&path).unwrap();
        let legacy = AnnIndex::load(&path).unwrap();
        assert_eq!((legacy.len(), legacy.codes()), (400, GraphCodes::Int8));
        assert_agrees_with_hnsw_rs(&legacy, &rows, &segment, |q| hnsw.search(q, 10, 100));
        assert_eq!(AnnIndex::checksum_as(&path, &before).unwrap(), before, "loading changes nothing on disk");
    }

    /// Recall@10 of the graph's own answers (before any re-score) against brute force on the f32
    /// rows, walking on int8 codes and on the rows, on clustered vectors like a real gallery's: near
    /// neighbours that differ by little, which is where coarse codes would lose the order.
    #[test]
    fn the_graph_finds_the_exact_top_10_on_codes_and_on_rows() {
        use crate::eval::synthetic::ClusteredVectors;
        let mut vectors = ClusteredVectors::new(3, 96, 40);
        let rows: Vec<Vec<f32>> = (0..250).flat_map(|_| vectors.panorama(16)).collect();
        let refs: Vec<&[f32]> = rows.iter().map(|r| r.as_slice()).collect();
        let dir = tempfile::tempdir().unwrap();
        let segment = segment_of(dir.path(), &rows);
        let queries: Vec<(Vec<f32>, std::collections::HashSet<u32>)> = (0..rows.len())
            .step_by(40)
            .map(|i| {
                let query = vectors.noisy(&rows[i]);
                let mut exact: Vec<(usize, f32)> =
                    rows.iter().enumerate().map(|(r, row)| (r, super::super::segment::dot(row, &query))).collect();
                exact.sort_by(|a, b| b.1.total_cmp(&a.1));
                (query, exact[..10].iter().map(|e| e.0 as u32).collect())
            })
            .collect();
        for codes in [GraphCodes::Int8, GraphCodes::Rows] {
            let ann = AnnIndex::build(&refs, AnnParams { codes, ..AnnParams::default() }).unwrap();
            assert_eq!(ann.codes(), codes);
            let found: usize = queries
                .iter()
                .map(|(query, truth)| {
                    ann.search(query, 10, 200, &segment).iter().filter(|(r, _)| truth.contains(r)).count()
                })
                .sum();
            let recall = found as f64 / (10 * queries.len()) as f64;
            assert!(recall >= 0.9, "{codes:?} graph recall@10 {recall:.3} against exact search");
        }
    }

    #[test]
    fn a_missing_dump_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        assert!(AnnIndex::load(&dir.path().join("nothing")).is_err());
    }
}
