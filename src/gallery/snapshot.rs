//! A consistent, immutable view of the gallery that searches read without taking any lock.
//!
//! Writers build a new snapshot (persistent maps make that O(log n)) and swap it in atomically;
//! a search keeps the `Arc` it started with, so segments it reads stay mapped until it is done.

use std::collections::HashSet;
use std::sync::Arc;

use rayon::prelude::*;
use serde::Serialize;

use super::ann::AnnIndex;
use super::live::LivePanoramas;
use super::local::LocalLayout;
use super::segment::{Segment, dot};
use super::store::{BBox, LocalFeatureView, SegmentView, StoreView};
use crate::windows::{Coverage, Window, WindowConfig};

/// How a gallery was built; fixed at creation, and checked whenever it is opened.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct GalleryConfig {
    /// The encoder id of every window descriptor, and of the queries it can answer.
    pub encoder: crate::encoder::EncoderId,
    pub windows: WindowConfig,
    pub dtype: super::segment::Dtype,
}

/// A live (searchable) panorama.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PanoramaRecord {
    pub id: i64,
    pub external_id: Option<String>,
    /// WGS84 (lat, lon) in degrees, when known.
    pub position: Option<(f64, f64)>,
    /// Compass bearing of the centre column (yaw 180°), when known.
    pub heading_deg: Option<f64>,
    pub captured_at: Option<String>,
    pub width: u32,
    pub height: u32,
    pub image_sha256: String,
    /// Relative to the gallery directory.
    pub image_path: String,
    /// What the image covers, when it is not a full 360° x 180° panorama.
    pub coverage: Option<Coverage>,
    pub created_at: String,
    pub updated_at: String,
    pub windows: WindowSpan,
}

/// Where a panorama's window descriptors are: contiguous rows of one segment, or the head.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "in", rename_all = "lowercase")]
pub enum WindowSpan {
    Segment {
        segment_id: i64,
        first_row: u32,
        count: u32,
    },
    Head {
        count: u32,
    },
    /// In a database table (the Postgres store), scored there.
    Table {
        count: u32,
    },
}

impl WindowSpan {
    pub fn count(&self) -> u32 {
        match *self {
            Self::Segment { count, .. } | Self::Head { count } | Self::Table { count } => count,
        }
    }
}

/// A sealed segment, its graph, and which window each row holds.
pub struct SealedSegment {
    pub(super) id: i64,
    /// Shared with later snapshots of a read-only gallery that reload the catalog (`refresh`).
    pub(super) data: Arc<Segment>,
    pub(super) ann: Option<Arc<AnnIndex>>,
    /// The checksums the catalog recorded (file, graph): with the id and files, what tells a
    /// refresh that a segment it already has open is the one the catalog names.
    pub(super) checksums: (Option<String>, Option<String>),
    /// (panorama id, window index) per row. Rows of tombstoned panoramas stay until compaction.
    pub(super) owners: Vec<(i64, u32)>,
    /// The segment file and graph directory, removed once compaction has retired the segment.
    pub(super) files: Vec<std::path::PathBuf>,
}

impl SegmentView for SealedSegment {
    /// A segment of at most `ef` rows is scanned, not searched through its graph (as qdrant's
    /// `full_scan_threshold`): the graph would visit about as many rows, and it can miss a cluster
    /// of near-identical windows cut off from its entry point (a flaky store test, 1 run in 50).
    fn candidates(&self, query: &[f32], k: usize, ef: usize, out: &mut Vec<i64>) {
        match &self.ann {
            Some(ann) if self.owners.len() > ef => {
                out.extend(ann.search(query, k, ef, &self.data).into_iter().map(|(row, _)| self.owners[row as usize].0))
            }
            _ => out.extend(self.owners.iter().map(|o| o.0)),
        }
    }

    fn window_scores(&self, panorama: &PanoramaRecord, query: &[f32]) -> Option<Vec<f32>> {
        match panorama.windows {
            WindowSpan::Segment { segment_id, first_row, count } if segment_id == self.id => {
                Some((first_row..first_row + count).map(|row| self.data.dot(row as usize, query)).collect())
            }
            _ => None,
        }
    }
}

/// Descriptors of one panorama not yet sealed: `count` rows of `dim` values.
#[derive(Debug, Clone, PartialEq)]
pub struct HeadEntry {
    pub panorama_id: i64,
    pub dim: usize,
    pub values: Vec<f32>,
}

impl HeadEntry {
    pub fn rows(&self) -> impl Iterator<Item = &[f32]> {
        self.values.chunks_exact(self.dim)
    }
}

/// The windows not sealed yet, per panorama; always scored exactly (it has no graph).
#[derive(Clone, Default)]
pub struct Head {
    pub(super) entries: imbl::OrdMap<i64, Arc<HeadEntry>>,
}

impl SegmentView for Head {
    fn candidates(&self, _query: &[f32], _k: usize, _ef: usize, out: &mut Vec<i64>) {
        out.extend(self.entries.keys().copied());
    }

    fn window_scores(&self, panorama: &PanoramaRecord, query: &[f32]) -> Option<Vec<f32>> {
        match panorama.windows {
            WindowSpan::Head { .. } => {
                self.entries.get(&panorama.id).map(|e| e.rows().map(|row| dot(row, query)).collect())
            }
            WindowSpan::Segment { .. } | WindowSpan::Table { .. } => None,
        }
    }
}

#[derive(Clone)]
pub struct Snapshot {
    pub(super) config: Arc<GalleryConfig>,
    pub(super) panoramas: LivePanoramas,
    pub(super) segments: imbl::OrdMap<i64, Arc<SealedSegment>>,
    pub(super) head: Head,
    /// The local-features sidecar, when the gallery keeps one.
    pub(super) local: Option<Arc<super::local::LocalFiles>>,
}

impl Snapshot {
    pub fn config(&self) -> &GalleryConfig {
        &self.config
    }

    pub fn panorama(&self, id: i64) -> Option<&Arc<PanoramaRecord>> {
        self.panoramas.get(id)
    }

    pub fn is_live(&self, id: i64) -> bool {
        self.panoramas.contains(id)
    }

    /// Live panoramas by id.
    pub fn panoramas(&self) -> impl Iterator<Item = &Arc<PanoramaRecord>> {
        self.panoramas.iter()
    }

    pub fn panorama_count(&self) -> usize {
        self.panoramas.len()
    }

    /// Sealed segments by id.
    pub(super) fn segments(&self) -> impl Iterator<Item = &Arc<SealedSegment>> {
        self.segments.values()
    }

    pub(super) fn head(&self) -> impl Iterator<Item = &Arc<HeadEntry>> {
        self.head.entries.values()
    }

    pub fn segment_count(&self) -> usize {
        self.segments.len()
    }

    /// Every segment a search asks: the sealed ones by id, then the head.
    fn segment_views(&self) -> impl Iterator<Item = &dyn SegmentView> {
        self.segments.values().map(|s| &**s as &dyn SegmentView).chain(std::iter::once(&self.head as &dyn SegmentView))
    }

    /// The segment that holds a panorama's windows.
    fn segment_of(&self, panorama: &PanoramaRecord) -> Option<&dyn SegmentView> {
        match panorama.windows {
            WindowSpan::Segment { segment_id, .. } => self.segments.get(&segment_id).map(|s| &**s as &dyn SegmentView),
            WindowSpan::Head { .. } => Some(&self.head),
            WindowSpan::Table { .. } => None,
        }
    }

    /// The descriptor length, once anything is stored.
    pub fn dim(&self) -> Option<usize> {
        self.segments.values().next().map(|s| s.data.dim()).or_else(|| self.head().next().map(|h| h.dim))
    }

    /// Windows of live panoramas, sealed and in the head.
    pub fn live_window_count(&self) -> usize {
        self.panoramas.window_count()
    }

    /// The planned windows of a panorama (the gallery's window plan at its size), in row order.
    pub fn windows_of(&self, panorama: &PanoramaRecord) -> anyhow::Result<Vec<Window>> {
        self.config.windows.plan_covering(panorama.width, panorama.height, panorama.coverage)
    }

    /// Whether a panorama's windows go round in a circle: its last window neighbours its first.
    pub fn windows_wrap(&self, panorama: &PanoramaRecord) -> bool {
        self.config.windows.cyclic && panorama.coverage.is_none_or(|c| c.wraps())
    }
}

impl LocalFeatureView for Snapshot {
    fn local_layout(&self) -> Option<&LocalLayout> {
        self.local.as_deref().map(super::local::LocalFiles::layout)
    }

    fn local_windows(&self, wanted: &[(&PanoramaRecord, u32)]) -> anyhow::Result<Vec<Option<Vec<i8>>>> {
        let Some(files) = &self.local else { return Ok(vec![None; wanted.len()]) };
        wanted.par_iter().map(|(p, index)| files.read_window(&p.image_sha256, *index)).collect()
    }

    fn local_blob(&self, panorama: &PanoramaRecord) -> anyhow::Result<Option<Vec<u8>>> {
        self.local.as_ref().map_or(Ok(None), |files| files.read(&panorama.image_sha256))
    }
}

impl StoreView for Snapshot {
    fn config(&self) -> &GalleryConfig {
        Snapshot::config(self)
    }

    fn dim(&self) -> Option<usize> {
        Snapshot::dim(self)
    }

    fn panorama(&self, id: i64) -> Option<&Arc<PanoramaRecord>> {
        Snapshot::panorama(self, id)
    }

    fn panoramas(&self) -> Box<dyn Iterator<Item = &Arc<PanoramaRecord>> + '_> {
        Box::new(Snapshot::panoramas(self))
    }

    fn panorama_count(&self) -> usize {
        Snapshot::panorama_count(self)
    }

    fn live_window_count(&self) -> usize {
        Snapshot::live_window_count(self)
    }

    fn panoramas_in(&self, bbox: Option<BBox>, limit: usize) -> Vec<&Arc<PanoramaRecord>> {
        self.panoramas.listed(bbox, limit)
    }

    fn panoramas_near(&self, center: (f64, f64), radius_m: f64) -> Vec<&Arc<PanoramaRecord>> {
        self.panoramas.near(center, radius_m)
    }

    fn candidates(&self, query: &[f32], k: usize, ef: usize) -> anyhow::Result<Vec<&Arc<PanoramaRecord>>> {
        // Each segment's graph is searched on the rayon pool: a query's latency is then about the
        // slowest segment's, not the sum of them all.
        let segments: Vec<&dyn SegmentView> = self.segment_views().collect();
        let owners: Vec<Vec<i64>> = segments
            .par_iter()
            .map(|segment| {
                let mut owners = Vec::new();
                segment.candidates(query, k, ef, &mut owners);
                owners
            })
            .collect();
        let ids: HashSet<i64> = owners.into_iter().flatten().collect();
        let mut found: Vec<_> = ids.into_iter().filter_map(|id| Snapshot::panorama(self, id)).collect();
        found.sort_by_key(|p| p.id);
        Ok(found)
    }

    /// Reads mmapped rows only, so it cannot fail.
    fn window_scores(&self, panoramas: &[&Arc<PanoramaRecord>], query: &[f32]) -> anyhow::Result<Vec<Vec<f32>>> {
        Ok(panoramas
            .par_iter()
            .map(|p| self.segment_of(p).and_then(|s| s.window_scores(p, query)).unwrap_or_default())
            .collect())
    }

    fn window_descriptors(&self, panoramas: &[&Arc<PanoramaRecord>]) -> anyhow::Result<Vec<Vec<Vec<f32>>>> {
        panoramas
            .iter()
            .map(|p| {
                let rows = match p.windows {
                    WindowSpan::Segment { segment_id, first_row, count } => self
                        .segments
                        .get(&segment_id)
                        .map(|s| (first_row..first_row + count).map(|r| s.data.row(r as usize)).collect()),
                    WindowSpan::Head { .. } => {
                        self.head.entries.get(&p.id).map(|e| e.rows().map(<[f32]>::to_vec).collect())
                    }
                    WindowSpan::Table { .. } => None,
                };
                rows.ok_or_else(|| anyhow::anyhow!("panorama {}: its windows are not in this gallery's view", p.id))
            })
            .collect()
    }
}
