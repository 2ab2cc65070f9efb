//! Compaction: segments with tombstoned rows rewritten into one, and tombstones purged.

use std::sync::Arc;

use serde::Serialize;

use super::snapshot::SealedSegment;
use super::{Gallery, remove_quietly};

impl Gallery {
    /// Rewrites every sealed segment that holds tombstoned rows (or all of them, when there are
    /// several) into one, and purges tombstones. Searches continue on the old segments meanwhile.
    pub async fn compact(&self) -> anyhow::Result<CompactReport> {
        self.ensure_writable()?;
        self.seal().await?;
        let _seal = self.seal_lock.lock().await;
        let snapshot = self.snapshot();
        let segments: Vec<Arc<SealedSegment>> = snapshot.segments().cloned().collect();
        let dead_rows: usize =
            segments.iter().map(|s| s.owners.iter().filter(|(p, _)| !snapshot.is_live(*p)).count()).sum();
        let mut report = CompactReport { segments_before: segments.len(), dead_rows, ..Default::default() };
        let head_purged = {
            let _guard = self.write_lock.lock().await;
            self.catalog.purge_head_tombstones().await?
        };
        self.remove_unreferenced_images(&head_purged).await?;
        report.purged_panoramas += head_purged.len();
        if segments.len() <= 1 && dead_rows == 0 {
            report.segments_after = segments.len();
            return Ok(report);
        }
        let mut rows = Vec::new();
        for segment in &segments {
            for (row, &(panorama_id, window_index)) in segment.owners.iter().enumerate() {
                if snapshot.is_live(panorama_id) {
                    rows.push((panorama_id, window_index, segment.data.row(row)));
                }
            }
        }
        let retired: Vec<i64> = segments.iter().map(|s| s.id).collect();
        let before = self.catalog.panoramas().await?.len();
        if rows.is_empty() {
            // Nothing live is left: retire the segments without writing an empty one.
            self.retire_empty_segments(&retired).await?;
        } else {
            self.write_segment(&snapshot, rows, &retired).await?;
        }
        report.purged_panoramas += before - self.catalog.panoramas().await?.len();
        for segment in &segments {
            for file in &segment.files {
                remove_quietly(file);
            }
        }
        report.segments_after = self.snapshot().segments().count();
        Ok(report)
    }
}

/// What compaction did.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct CompactReport {
    pub segments_before: usize,
    pub segments_after: usize,
    pub dead_rows: usize,
    pub purged_panoramas: usize,
}
