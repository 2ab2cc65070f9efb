//! A segment's HNSW graph as one flat file that is mapped, not rebuilt: opening it costs a
//! parse of its upper layers, not a reload of every node (hnsw_rs's reload took 3.5-4.6 s for a
//! 500,000-row segment). `super::hnsw` builds the graph (hnsw_rs did, and its old dumps still
//! convert to this format); this module holds its links and searches them.
//!
//! Layout (little endian, every field 4-byte aligned):
//!
//! | offset | size | field |
//! |---|---|---|
//! | 0 | 8 | magic `PANOHNSW` |
//! | 8 | 4 | format version (1) |
//! | 12 | 4 | code dim: 0 when the graph scores the segment's own rows |
//! | 16 | 8 | node count n |
//! | 24 | 4 | layer-0 slots m0 |
//! | 28 | 4 | upper-layer slots m |
//! | 32 | 4 | entry node |
//! | 36 | 4 | top level |
//! | 40 | 8 | nodes above layer 0 |
//! | 48 | 16 | reserved, zero |
//! | 64 | 4 dim | per-dimension scales of the int8 codes (f32) |
//! | | n dim, padded to 4 | int8 codes, row-major |
//! | | 4 n (1 + m0) | layer 0: per node its link count, then m0 slots |
//! | | | per node above layer 0, in row order: its row, its level L, then L blocks of (count, m slots) |
//!
//! Every count and link is checked when the file is opened, so the search never indexes out of
//! bounds, whatever the bytes (the catalog's checksum comes first anyway).

use std::cmp::Reverse;
use std::collections::{BinaryHeap, HashMap};
use std::fs::File;
use std::path::Path;

use anyhow::{Context, ensure};
use memmap2::Mmap;

use super::quant::Quantizer;

const MAGIC: &[u8; 8] = b"PANOHNSW";
const VERSION: u32 = 1;
const HEADER_LEN: usize = 64;
/// Far above what any build makes (links are capped at 2 x 256); a header that says more is damaged.
const MAX_SLOTS: usize = 1024;
/// The builders' layer count (hnsw_rs's and `super::hnsw`'s).
const MAX_LEVEL: usize = super::hnsw::MAX_LEVELS;

/// A graph's links, as a builder hands them over: per node (row order) its links per level.
pub struct Links {
    pub per_node: Vec<Vec<Vec<u32>>>,
    pub entry: u32,
}

/// What a graph scores its nodes with while it walks.
pub enum Scorer<'a> {
    /// Int8 codes in the graph file.
    Codes,
    /// The segment's own rows, scored by the caller.
    Rows(&'a dyn Fn(u32) -> f32),
}

enum Bytes {
    Owned(Vec<u8>),
    Mapped(Mmap),
}

impl Bytes {
    fn as_slice(&self) -> &[u8] {
        match self {
            Self::Owned(bytes) => bytes,
            Self::Mapped(map) => map,
        }
    }
}

/// A graph opened from its file (or built in memory in the same layout).
pub struct FlatGraph {
    bytes: Bytes,
    count: usize,
    code_dim: usize,
    quantizer: Option<Quantizer>,
    m0: usize,
    m: usize,
    entry: u32,
    top: usize,
    codes_at: usize,
    links0_at: usize,
    /// Node → byte offset of its level-1 block, for the nodes above layer 0.
    upper: HashMap<u32, usize>,
}

fn u32_at(bytes: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(bytes[at..at + 4].try_into().expect("4 bytes"))
}

fn padded(n: usize) -> usize {
    n.div_ceil(4) * 4
}

impl FlatGraph {
    /// Lays out `links`, and the nodes' int8 codes (row-major) with their scales where given, in the
    /// file format.
    pub fn encode(links: &Links, codes: Option<(&Quantizer, &[i8])>) -> anyhow::Result<Vec<u8>> {
        let n = links.per_node.len();
        ensure!(n > 0 && (links.entry as usize) < n, "a graph needs nodes and an entry among them");
        let m0 = links.per_node.iter().map(|l| l.first().map_or(0, Vec::len)).max().unwrap_or(0).max(1);
        let m = links.per_node.iter().flat_map(|l| l.iter().skip(1).map(Vec::len)).max().unwrap_or(0).max(1);
        let top = links.per_node[links.entry as usize].len().saturating_sub(1);
        ensure!(m0 <= MAX_SLOTS && m <= MAX_SLOTS, "{m0}/{m} links a node is more than the format holds");
        let upper_nodes = links.per_node.iter().filter(|l| l.len() > 1).count();
        let code_dim = codes.map_or(0, |(q, _)| q.dim());
        let mut out = Vec::with_capacity(HEADER_LEN + 4 * code_dim + padded(n * code_dim) + 4 * n * (1 + m0));
        out.extend_from_slice(MAGIC);
        for word in [VERSION, code_dim as u32] {
            out.extend_from_slice(&word.to_le_bytes());
        }
        out.extend_from_slice(&(n as u64).to_le_bytes());
        for word in [m0 as u32, m as u32, links.entry, top as u32] {
            out.extend_from_slice(&word.to_le_bytes());
        }
        out.extend_from_slice(&(upper_nodes as u64).to_le_bytes());
        out.resize(HEADER_LEN, 0);
        if let Some((quantizer, codes)) = codes {
            ensure!(codes.len() == n * code_dim, "{} codes for {n} nodes of {code_dim}", codes.len());
            quantizer.scales().iter().for_each(|s| out.extend_from_slice(&s.to_le_bytes()));
            out.extend(codes.iter().map(|&c| c as u8));
            out.resize(padded(out.len()), 0);
        }
        let block = |out: &mut Vec<u8>, ids: &[u32], slots: usize| {
            out.extend_from_slice(&(ids.len() as u32).to_le_bytes());
            (0..slots).for_each(|i| out.extend_from_slice(&ids.get(i).copied().unwrap_or(0).to_le_bytes()));
        };
        for node in &links.per_node {
            block(&mut out, node.first().map_or(&[][..], Vec::as_slice), m0);
        }
        for (row, node) in links.per_node.iter().enumerate().filter(|(_, l)| l.len() > 1) {
            out.extend_from_slice(&(row as u32).to_le_bytes());
            out.extend_from_slice(&((node.len() - 1) as u32).to_le_bytes());
            for level in &node[1..] {
                block(&mut out, level, m);
            }
        }
        Ok(out)
    }

    /// The graph in `bytes`, checked throughout.
    pub fn from_bytes(bytes: Vec<u8>) -> anyhow::Result<Self> {
        Self::parse(Bytes::Owned(bytes))
    }

    /// The graph's bytes, as its file holds them.
    pub fn bytes(&self) -> &[u8] {
        self.bytes.as_slice()
    }

    /// Maps the graph file at `path`.
    pub fn open(path: &Path) -> anyhow::Result<Self> {
        let file = File::open(path).with_context(|| format!("opening {}", path.display()))?;
        // SAFETY: graph files are written once through a `.part` directory and never changed after.
        let map = unsafe { Mmap::map(&file) }.with_context(|| format!("mapping {}", path.display()))?;
        Self::parse(Bytes::Mapped(map)).with_context(|| format!("reading graph {}", path.display()))
    }

    fn parse(bytes: Bytes) -> anyhow::Result<Self> {
        let b = bytes.as_slice();
        ensure!(b.len() >= HEADER_LEN && &b[..8] == MAGIC, "not a graph file");
        let version = u32_at(b, 8);
        ensure!(version == VERSION, "graph format version {version}, expected {VERSION}");
        let code_dim = u32_at(b, 12) as usize;
        let count = u64::from_le_bytes(b[16..24].try_into().expect("8 bytes"));
        let (m0, m, entry, top) =
            (u32_at(b, 24) as usize, u32_at(b, 28) as usize, u32_at(b, 32), u32_at(b, 36) as usize);
        let upper_nodes = u64::from_le_bytes(b[40..48].try_into().expect("8 bytes"));
        ensure!(count > 0 && count < u32::MAX as u64 && (entry as u64) < count, "corrupt graph header");
        ensure!(
            (1..=MAX_SLOTS).contains(&m0) && (1..=MAX_SLOTS).contains(&m) && top < MAX_LEVEL,
            "corrupt graph header"
        );
        ensure!(code_dim <= 1 << 20 && upper_nodes <= count, "corrupt graph header");
        let n = count as usize;
        let codes_at = HEADER_LEN + 4 * code_dim;
        let links0_at = codes_at + if code_dim > 0 { padded(n * code_dim) } else { 0 };
        let upper_at =
            n.checked_mul(4 * (1 + m0)).and_then(|l| l.checked_add(links0_at)).context("graph size overflows")?;
        ensure!(b.len() >= upper_at, "graph is {} bytes, its layer 0 ends at {upper_at}", b.len());
        let quantizer = if code_dim > 0 {
            let scales: Vec<f32> =
                b[HEADER_LEN..codes_at].chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().expect("4"))).collect();
            Some(Quantizer::from_scales(scales)?)
        } else {
            None
        };
        let check_block = |at: usize, slots: usize| -> anyhow::Result<()> {
            let len = u32_at(b, at) as usize;
            ensure!(len <= slots, "a node claims {len} links in {slots} slots");
            for i in 0..len {
                ensure!((u32_at(b, at + 4 + 4 * i) as u64) < count, "a link points past the last node");
            }
            Ok(())
        };
        for node in 0..n {
            check_block(links0_at + 4 * node * (1 + m0), m0)?;
        }
        let mut upper = HashMap::with_capacity(upper_nodes as usize);
        let mut at = upper_at;
        for _ in 0..upper_nodes {
            ensure!(b.len() >= at + 8, "the upper layers are cut short");
            let (row, levels) = (u32_at(b, at), u32_at(b, at + 4) as usize);
            ensure!((row as u64) < count && (1..=top).contains(&levels), "a node of the upper layers is damaged");
            let end = at + 8 + levels * 4 * (1 + m);
            ensure!(b.len() >= end, "the upper layers are cut short");
            for level in 0..levels {
                check_block(at + 8 + level * 4 * (1 + m), m)?;
            }
            ensure!(upper.insert(row, at + 8).is_none(), "node {row} is listed twice in the upper layers");
            at = end;
        }
        ensure!(at == b.len(), "graph is {} bytes, its layers end at {at}", b.len());
        if top > 0 {
            let levels = upper.get(&entry).map(|&o| u32_at(b, o - 4) as usize);
            ensure!(levels == Some(top), "the entry node does not reach the top level");
        }
        Ok(Self { bytes, count: n, code_dim, quantizer, m0, m, entry, top, codes_at, links0_at, upper })
    }

    pub fn len(&self) -> usize {
        self.count
    }

    /// Whether the graph walks on its own int8 codes (else on the segment's rows).
    pub fn has_codes(&self) -> bool {
        self.code_dim > 0
    }

    pub fn code_dim(&self) -> usize {
        self.code_dim
    }

    fn block(&self, at: usize) -> impl Iterator<Item = u32> + '_ {
        let b = self.bytes.as_slice();
        let len = u32_at(b, at) as usize;
        b[at + 4..at + 4 + 4 * len].chunks_exact(4).map(|c| u32::from_le_bytes(c.try_into().expect("4 bytes")))
    }

    fn links(&self, node: u32, level: usize) -> impl Iterator<Item = u32> + '_ {
        let at = if level == 0 {
            Some(self.links0_at + 4 * node as usize * (1 + self.m0))
        } else {
            self.upper
                .get(&node)
                .filter(|&&o| level <= u32_at(self.bytes.as_slice(), o - 4) as usize)
                .map(|&o| o + (level - 1) * 4 * (1 + self.m))
        };
        at.into_iter().flat_map(move |at| self.block(at))
    }

    fn codes(&self, node: u32) -> &[i8] {
        let at = self.codes_at + node as usize * self.code_dim;
        let bytes = &self.bytes.as_slice()[at..at + self.code_dim];
        // SAFETY: i8 and u8 have the same size, alignment and every bit pattern valid.
        unsafe { std::slice::from_raw_parts(bytes.as_ptr().cast::<i8>(), bytes.len()) }
    }

    /// The `k` nodes most similar to `query` with search breadth `ef`, as (node, similarity), best
    /// first: greedy descent through the upper layers, then a best-first search of layer 0.
    pub fn search(&self, query: &[f32], k: usize, ef: usize, scorer: Scorer<'_>) -> Vec<(u32, f32)> {
        let weighted = self.quantizer.as_ref().map(|q| q.weighted_query(query));
        let score = |node: u32| -> f32 {
            match (&scorer, &weighted) {
                (Scorer::Rows(row_score), _) => row_score(node),
                (Scorer::Codes, Some(w)) => super::quant::code_dot(w, self.codes(node)),
                (Scorer::Codes, None) => f32::NEG_INFINITY,
            }
        };
        if k == 0 {
            return Vec::new();
        }
        let ef = ef.max(k);
        let (mut at, mut best) = (self.entry, score(self.entry));
        for level in (1..=self.top).rev() {
            loop {
                let mut moved = false;
                for next in self.links(at, level) {
                    let s = score(next);
                    if s > best {
                        (at, best, moved) = (next, s, true);
                    }
                }
                if !moved {
                    break;
                }
            }
        }
        let mut visited = vec![0u64; self.count.div_ceil(64)];
        let mut visit = |node: u32| {
            let (word, bit) = (node as usize / 64, 1u64 << (node % 64));
            let new = visited[word] & bit == 0;
            visited[word] |= bit;
            new
        };
        visit(at);
        let mut candidates = BinaryHeap::from([(Similarity(best), at)]);
        let mut found = BinaryHeap::from([Reverse((Similarity(best), at))]);
        while let Some((Similarity(s), node)) = candidates.pop() {
            let worst = found.peek().map_or(f32::NEG_INFINITY, |Reverse((w, _))| w.0);
            if found.len() >= ef && s < worst {
                break;
            }
            for next in self.links(node, 0) {
                if !visit(next) {
                    continue;
                }
                let s = score(next);
                let worst = found.peek().map_or(f32::NEG_INFINITY, |Reverse((w, _))| w.0);
                if found.len() < ef || s > worst {
                    candidates.push((Similarity(s), next));
                    found.push(Reverse((Similarity(s), next)));
                    if found.len() > ef {
                        found.pop();
                    }
                }
            }
        }
        let mut out: Vec<(u32, f32)> = found.into_iter().map(|Reverse((s, node))| (node, s.0)).collect();
        out.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        out.truncate(k);
        out
    }
}

/// An f32 ordered by `total_cmp`, for the heaps.
#[derive(Clone, Copy)]
struct Similarity(f32);

impl PartialEq for Similarity {
    fn eq(&self, other: &Self) -> bool {
        self.cmp(other).is_eq()
    }
}

impl Eq for Similarity {}

impl PartialOrd for Similarity {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}

impl Ord for Similarity {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        self.0.total_cmp(&other.0)
    }
}

/// Reads a flat graph's bytes for a fuzz target: every check, then a search.
#[cfg(any(test, feature = "fuzzing"))]
pub fn read_for_fuzzing(bytes: &[u8]) -> anyhow::Result<usize> {
    let graph = FlatGraph::from_bytes(bytes.to_vec())?;
    let query = vec![0.1f32; graph.code_dim().max(1)];
    let rows = |node: u32| node as f32;
    let scorer = if graph.has_codes() { Scorer::Codes } else { Scorer::Rows(&rows) };
    let found = graph.search(&query, 3, 8, scorer);
    if found.is_empty() {
        anyhow::bail!("a search found nothing");
    }
    Ok(graph.len())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A ring of n nodes, each linked to its two neighbours, node 0 also on level 1 with node n/2.
    fn ring(n: u32) -> Links {
        let per_node = (0..n)
            .map(|i| {
                let mut levels = vec![vec![(i + 1) % n, (i + n - 1) % n]];
                if i == 0 || i == n / 2 {
                    levels.push(vec![if i == 0 { n / 2 } else { 0 }]);
                }
                levels
            })
            .collect();
        Links { per_node, entry: 0 }
    }

    #[test]
    fn a_search_walks_the_links_to_the_best_nodes() {
        let graph = FlatGraph::from_bytes(FlatGraph::encode(&ring(100), None).unwrap()).unwrap();
        assert_eq!((graph.len(), graph.has_codes(), graph.top), (100, false, 1));
        // Similarity peaks at node 70: the walk must go round the ring to it.
        let score = |node: u32| -((node as f32 - 70.0).abs());
        let found = graph.search(&[], 3, 4, Scorer::Rows(&score));
        assert_eq!(found.iter().map(|f| f.0).collect::<Vec<_>>(), [70, 69, 71]);
        assert_eq!(found[0].1, 0.0);
    }

    #[test]
    fn codes_round_trip_and_score_like_the_rows() {
        let rows: Vec<Vec<f32>> =
            (0..10).map(|i| (0..4).map(|d| ((i * 3 + d) % 7) as f32 / 7.0 - 0.4).collect()).collect();
        let refs: Vec<&[f32]> = rows.iter().map(Vec::as_slice).collect();
        let quantizer = Quantizer::fit(&refs).unwrap();
        let codes: Vec<i8> = refs.iter().flat_map(|r| quantizer.encode(r)).collect();
        let graph = FlatGraph::from_bytes(FlatGraph::encode(&ring(10), Some((&quantizer, &codes))).unwrap()).unwrap();
        assert_eq!(graph.code_dim(), 4);
        let query = rows[6].clone();
        let exact: Vec<f32> = rows.iter().map(|r| r.iter().zip(&query).map(|(a, b)| a * b).sum()).collect();
        for (node, s) in graph.search(&query, 10, 10, Scorer::Codes) {
            assert!((s - exact[node as usize]).abs() < 0.02, "node {node}: {s} against {}", exact[node as usize]);
        }
    }

    #[test]
    fn damaged_bytes_are_refused_not_searched() {
        let bytes = FlatGraph::encode(&ring(20), None).unwrap();
        let mut link_past_the_end = bytes.clone();
        let first_link = HEADER_LEN + 4;
        link_past_the_end[first_link..first_link + 4].copy_from_slice(&20u32.to_le_bytes());
        let mut too_many_links = bytes.clone();
        too_many_links[HEADER_LEN..HEADER_LEN + 4].copy_from_slice(&3u32.to_le_bytes());
        let mut entry_off_the_top = bytes.clone();
        entry_off_the_top[32..36].copy_from_slice(&5u32.to_le_bytes());
        for (what, damaged) in [
            ("cut short", bytes[..bytes.len() - 4].to_vec()),
            ("a link past the end", link_past_the_end),
            ("more links than slots", too_many_links),
            ("an entry below the top", entry_off_the_top),
            ("trailing bytes", [bytes.clone(), vec![0; 4]].concat()),
        ] {
            assert!(FlatGraph::from_bytes(damaged).is_err(), "{what} was accepted");
        }
        assert_eq!(read_for_fuzzing(&bytes).unwrap(), 20);
    }
}
