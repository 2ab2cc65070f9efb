//! panoloc's HNSW construction (Malkov and Yashunin, with hnswlib's neighbour heuristic), inserting
//! on the rayon pool. It hands its links to [`super::graph::FlatGraph`], which keeps and searches them.
//!
//! hnsw_rs built the graphs before. Its insertion allocates an `Arc` for every candidate it keeps,
//! hashes every node it visits and bumps shared reference counts from both cores: sealing 10^6
//! rows into two segments took 424 s with it and 205 s with this builder (docs/BENCHMARKS.md). Here
//! a node's links are plain ids with their distances behind one small lock per node, the visited set
//! is an epoch-marked array per worker, and every heap holds `(distance, id)` pairs.
//!
//! Levels are drawn from a fixed seed, so the layer structure is the same on every build; the
//! links themselves depend on the order the two cores insert in, as with any parallel HNSW.

use std::cmp::{Ordering, Reverse};
use std::collections::BinaryHeap;
use std::sync::{Mutex, RwLock};

use rayon::prelude::*;

use super::graph::Links;
use crate::rng::Rng;

/// The most levels a graph has (hnsw_rs's count, which the flat format also caps).
pub const MAX_LEVELS: usize = 16;

/// The distance between two nodes of the graph being built (smaller is nearer).
pub trait NodeDistance: Sync {
    fn distance(&self, a: u32, b: u32) -> f32;

    /// Asks the CPU to start loading what `distance` will read of `node` (see [`prefetch`]).
    fn prefetch(&self, _node: u32) {}
}

/// Starts loading `values` into the cache. A segment's codes are hundreds of MB, so most nodes a
/// search reaches are in no cache: loading a node's neighbours together, before their distances are
/// taken, overlaps the misses instead of paying them one after another.
pub fn prefetch<T>(values: &[T]) {
    #[cfg(target_arch = "x86_64")]
    {
        let start = values.as_ptr().cast::<i8>();
        for offset in (0..std::mem::size_of_val(values)).step_by(64) {
            // SAFETY: prefetching is a hint; it reads nothing and faults on no address. `offset`
            // stays within `values`, so the pointer arithmetic does too.
            unsafe { std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(start.add(offset)) };
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = values;
}

/// A node and its distance from some other node, ordered by distance, then id.
#[derive(Clone, Copy, Debug)]
struct Near {
    dist: f32,
    id: u32,
}

impl PartialEq for Near {
    fn eq(&self, other: &Self) -> bool {
        self.cmp(other).is_eq()
    }
}

impl Eq for Near {}

impl PartialOrd for Near {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

impl Ord for Near {
    fn cmp(&self, other: &Self) -> Ordering {
        self.dist.total_cmp(&other.dist).then(self.id.cmp(&other.id))
    }
}

/// Nodes seen by one search: a node is visited when its mark equals the current epoch, so a new
/// search costs one increment, not a clear of `n` marks.
struct Visited {
    marks: Vec<u32>,
    epoch: u32,
}

impl Visited {
    fn new(n: usize) -> Self {
        Self { marks: vec![0; n], epoch: 0 }
    }

    fn start(&mut self) {
        self.epoch = self.epoch.wrapping_add(1);
        if self.epoch == 0 {
            self.marks.iter_mut().for_each(|m| *m = 0);
            self.epoch = 1;
        }
    }

    /// Marks `node`; true where it was not yet visited in this search.
    fn first_visit(&mut self, node: u32) -> bool {
        let mark = &mut self.marks[node as usize];
        let new = *mark != self.epoch;
        *mark = self.epoch;
        new
    }
}

/// Per-worker scratch, kept across insertions.
struct Scratch {
    visited: Visited,
    ids: Vec<u32>,
}

/// The graph under construction: per node, per level, its links with their distances.
struct Builder<'d, D: NodeDistance> {
    distance: &'d D,
    /// Links allowed per node on the upper levels; twice that on level 0.
    max_links: usize,
    ef_construction: usize,
    levels: Vec<u8>,
    links: Vec<Mutex<Vec<Vec<Near>>>>,
    /// The entry node and its level.
    entry: RwLock<(u32, usize)>,
}

/// Builds an HNSW graph over nodes `0..n` with `max_links` links a node on the upper levels (twice
/// that on level 0) and a candidate list of `ef_construction` per insertion.
pub fn build<D: NodeDistance>(n: usize, max_links: usize, ef_construction: usize, distance: &D) -> Links {
    assert!(n > 0 && n < u32::MAX as usize && max_links > 0, "a graph needs nodes and links");
    let levels = draw_levels(n, max_links);
    let links = levels.iter().map(|&l| Mutex::new(vec![Vec::new(); l as usize + 1])).collect();
    let builder = Builder {
        distance,
        max_links,
        ef_construction: ef_construction.max(1),
        entry: RwLock::new((0, levels[0] as usize)),
        levels,
        links,
    };
    (1..n as u32).into_par_iter().with_min_len(64).for_each_init(
        || Scratch { visited: Visited::new(n), ids: Vec::new() },
        |scratch, node| builder.insert(node, scratch),
    );
    let entry = builder.entry.read().expect("no insertion panicked").0;
    let per_node = builder
        .links
        .into_iter()
        .map(|node| {
            let levels = node.into_inner().expect("no insertion panicked");
            levels.into_iter().map(|level| level.into_iter().map(|near| near.id).collect()).collect()
        })
        .collect();
    Links { per_node, entry }
}

/// Each node's level, geometric with ratio `1 / max_links` (the paper's `mL = 1 / ln M`).
fn draw_levels(n: usize, max_links: usize) -> Vec<u8> {
    let scale = 1.0 / (max_links.max(2) as f64).ln();
    let mut rng = Rng::new(0x5eed_4e57);
    (0..n)
        .map(|_| {
            let u = 1.0 - rng.next_f64();
            ((-u.ln() * scale) as usize).min(MAX_LEVELS - 1) as u8
        })
        .collect()
}

impl<D: NodeDistance> Builder<'_, D> {
    fn max_at(&self, level: usize) -> usize {
        if level == 0 { 2 * self.max_links } else { self.max_links }
    }

    fn dist(&self, a: u32, b: u32) -> f32 {
        self.distance.distance(a, b)
    }

    /// Copies `node`'s links on `level` into `out`, holding its lock only for the copy.
    fn neighbours(&self, node: u32, level: usize, out: &mut Vec<u32>) {
        out.clear();
        let links = self.links[node as usize].lock().expect("no insertion panicked");
        if let Some(level) = links.get(level) {
            out.extend(level.iter().map(|near| near.id));
        }
    }

    fn insert(&self, node: u32, scratch: &mut Scratch) {
        let level = self.levels[node as usize] as usize;
        let (entry, top) = *self.entry.read().expect("no insertion panicked");
        let mut nearest = Near { dist: self.dist(node, entry), id: entry };
        for l in (level + 1..=top).rev() {
            nearest = self.greedy(node, nearest, l, scratch);
        }
        for l in (0..=level.min(top)).rev() {
            let found = self.search_level(node, nearest, l, scratch);
            let Some(&closest) = found.first() else { continue };
            let chosen = self.select(found, self.max_at(l));
            self.link(node, l, &chosen);
            for near in &chosen {
                self.link(near.id, l, &[Near { dist: near.dist, id: node }]);
            }
            nearest = closest;
        }
        if level > top {
            let mut entry = self.entry.write().expect("no insertion panicked");
            if level > entry.1 {
                *entry = (node, level);
            }
        }
    }

    /// Walks `level` from `from` to the nearest node it reaches by single steps.
    fn greedy(&self, node: u32, mut from: Near, level: usize, scratch: &mut Scratch) -> Near {
        loop {
            let mut moved = false;
            self.neighbours(from.id, level, &mut scratch.ids);
            for &next in &scratch.ids {
                let dist = self.dist(node, next);
                if dist < from.dist {
                    from = Near { dist, id: next };
                    moved = true;
                }
            }
            if !moved {
                return from;
            }
        }
    }

    /// The `ef_construction` nodes of `level` nearest `node`, nearest first (best-first search).
    fn search_level(&self, node: u32, from: Near, level: usize, scratch: &mut Scratch) -> Vec<Near> {
        let ef = self.ef_construction;
        scratch.visited.start();
        scratch.visited.first_visit(node);
        scratch.visited.first_visit(from.id);
        let mut candidates = BinaryHeap::from([Reverse(from)]);
        let mut found = BinaryHeap::with_capacity(ef + 1);
        if from.id != node {
            found.push(from);
        }
        let mut ids = std::mem::take(&mut scratch.ids);
        while let Some(Reverse(current)) = candidates.pop() {
            if found.len() >= ef && found.peek().is_some_and(|worst: &Near| current.dist > worst.dist) {
                break;
            }
            self.neighbours(current.id, level, &mut ids);
            ids.retain(|&next| scratch.visited.first_visit(next));
            ids.iter().for_each(|&next| self.distance.prefetch(next));
            for &next in &ids {
                let near = Near { dist: self.dist(node, next), id: next };
                if found.len() < ef || found.peek().is_some_and(|worst| near.dist < worst.dist) {
                    candidates.push(Reverse(near));
                    found.push(near);
                    if found.len() > ef {
                        found.pop();
                    }
                }
            }
        }
        scratch.ids = ids;
        found.into_sorted_vec()
    }

    /// hnswlib's heuristic: from `sorted` (nearest first), keeps a node unless a node already kept
    /// is nearer to it than the base is, up to `max`; so links spread over directions, not one cluster.
    fn select(&self, sorted: Vec<Near>, max: usize) -> Vec<Near> {
        if sorted.len() <= max {
            return sorted;
        }
        let mut kept: Vec<Near> = Vec::with_capacity(max);
        for candidate in sorted {
            if kept.len() >= max {
                break;
            }
            if kept.iter().all(|k| self.dist(candidate.id, k.id) > candidate.dist) {
                kept.push(candidate);
            }
        }
        kept
    }

    /// Adds `new` (distances from `node`) to `node`'s links on `level`, pruning with the heuristic
    /// when they overflow.
    fn link(&self, node: u32, level: usize, new: &[Near]) {
        let max = self.max_at(level);
        let mut all = self.links[node as usize].lock().expect("no insertion panicked");
        let links = &mut all[level];
        for near in new {
            if near.id != node && !links.iter().any(|l| l.id == near.id) {
                links.push(*near);
            }
        }
        if links.len() > max {
            let mut sorted = std::mem::take(links);
            sorted.sort_unstable();
            *links = self.select(sorted, max);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::graph::{FlatGraph, Scorer};
    use super::*;

    /// Squared Euclidean distance over points in the plane: easy to reason about.
    struct Plane(Vec<[f32; 2]>);

    impl Plane {
        fn squared(&self, a: u32, b: u32) -> f32 {
            let (p, q) = (self.0[a as usize], self.0[b as usize]);
            (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)
        }
    }

    impl NodeDistance for Plane {
        fn distance(&self, a: u32, b: u32) -> f32 {
            self.squared(a, b)
        }
    }

    fn random_plane(n: usize, seed: u64) -> Plane {
        let mut rng = Rng::new(seed);
        Plane((0..n).map(|_| [rng.next_f64() as f32, rng.next_f64() as f32]).collect())
    }

    /// The `k` nodes nearest node `q`, by the flat graph's own search.
    fn search(graph: &FlatGraph, points: &Plane, q: u32, k: usize, ef: usize) -> Vec<u32> {
        let similarity = |id: u32| -points.squared(q, id);
        graph.search(&[], k, ef, Scorer::Rows(&similarity)).into_iter().map(|(id, _)| id).collect()
    }

    #[test]
    fn every_link_is_a_real_other_node_within_the_level_caps_and_the_entry_is_on_top() {
        let points = random_plane(3_000, 7);
        let links = build(points.0.len(), 8, 64, &points);
        let n = links.per_node.len();
        let top = links.per_node[links.entry as usize].len();
        for (node, levels) in links.per_node.iter().enumerate() {
            assert!(!levels.is_empty() && levels.len() <= top, "node {node} has {} levels", levels.len());
            for (level, ids) in levels.iter().enumerate() {
                assert!(ids.len() <= if level == 0 { 16 } else { 8 }, "node {node} level {level}: {}", ids.len());
                let mut sorted = ids.clone();
                sorted.sort_unstable();
                sorted.dedup();
                assert_eq!(sorted.len(), ids.len(), "node {node} links one node twice");
                for &id in ids {
                    assert!((id as usize) < n && id as usize != node, "node {node} links {id}");
                    assert!(links.per_node[id as usize].len() > level, "{node} links {id} on a level {id} lacks");
                }
            }
        }
        assert!(top > 1, "3,000 nodes at 8 links should reach level 1");
    }

    #[test]
    fn every_node_is_reachable_and_the_search_finds_the_true_nearest() {
        let points = random_plane(5_000, 11);
        let links = build(points.0.len(), 8, 100, &points);
        // Reachability on level 0 from the entry, by breadth-first walk.
        let mut seen = vec![false; links.per_node.len()];
        let mut queue = vec![links.entry];
        seen[links.entry as usize] = true;
        while let Some(node) = queue.pop() {
            for &nb in &links.per_node[node as usize][0] {
                if !std::mem::replace(&mut seen[nb as usize], true) {
                    queue.push(nb);
                }
            }
        }
        // Concurrent inserts that prune a node's last in-link can orphan it now and then (1 of 5,000
        // once, in CI at stop 38, on 2 loaded cores); a few in 5,000 is that, many is a broken build.
        let unreachable = seen.iter().filter(|&&s| !s).count();
        assert!(unreachable <= 5, "{unreachable} nodes unreachable");
        // Recall@10 of the graph's search against brute force, for 200 nodes as queries.
        let graph = FlatGraph::from_bytes(FlatGraph::encode(&links, None).unwrap()).unwrap();
        let mut hits = 0;
        for q in (0..5_000u32).step_by(25) {
            let mut exact: Vec<Near> = (0..5_000u32).map(|id| Near { dist: points.squared(q, id), id }).collect();
            exact.sort_unstable();
            let truth: Vec<u32> = exact.iter().take(10).map(|n| n.id).collect();
            let got = search(&graph, &points, q, 10, 40);
            hits += truth.iter().filter(|t| got.contains(t)).count();
        }
        let recall = hits as f64 / 2_000.0;
        assert!(recall >= 0.98, "recall@10 {recall}");
    }

    #[test]
    fn levels_are_drawn_from_a_fixed_seed_and_thin_out_geometrically() {
        let levels = draw_levels(100_000, 16);
        assert_eq!(levels, draw_levels(100_000, 16));
        let above = |l: u8| levels.iter().filter(|&&x| x >= l).count() as f64;
        // P(level >= 1) = 1/16 with mL = 1/ln 16.
        let ratio = above(1) / levels.len() as f64;
        assert!((ratio - 1.0 / 16.0).abs() < 0.005, "{ratio}");
        assert!(above(2) < above(1) / 8.0);
    }
}
