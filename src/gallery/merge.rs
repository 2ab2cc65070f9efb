//! The merge policy: folds small segments into larger ones, so a gallery sealed every few thousand
//! windows keeps a few large segments (each searched through one graph) instead of hundreds.
//!
//! Tiered, as tantivy's log merge policy: a segment's tier is how many times `merge_factor` its live
//! rows are above the seal threshold, and `merge_factor` segments of one tier merge into one of the
//! next. Each row is then rewritten once per tier (log_factor of the gallery's size over the
//! threshold), not once per seal, and at most `merge_factor - 1` segments wait in each tier.
//! Segments of `max_segment_rows` or more are left alone: one graph build must stay bounded.

use std::sync::Arc;

use serde::Serialize;

use super::Gallery;
use super::snapshot::SealedSegment;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MergePolicy {
    /// How many segments of one tier merge into one; also the ratio between tiers.
    pub merge_factor: usize,
    /// A segment with this many live rows or more is never merged.
    pub max_segment_rows: usize,
}

impl Default for MergePolicy {
    fn default() -> Self {
        // 4: each row is rewritten about 4 times on the way to 10^6 windows from 4,096-window seals.
        // 2^21 rows: one graph build of about 15 minutes on two cores (BENCHMARKS, 10^6 windows).
        Self { merge_factor: 4, max_segment_rows: 1 << 21 }
    }
}

impl MergePolicy {
    /// The segments to merge next, smallest first, given each segment's (id, live rows) and the
    /// seal threshold (the size of tier 0); None when no tier is full.
    pub fn pick(&self, segments: &[(i64, usize)], seal_threshold: usize) -> Option<Vec<i64>> {
        let factor = self.merge_factor.max(2);
        let tier = |rows: usize| {
            let (mut tier, mut bound) = (0u32, seal_threshold.max(1).saturating_mul(factor));
            while rows >= bound {
                tier += 1;
                bound = bound.saturating_mul(factor);
            }
            tier
        };
        let mut candidates: Vec<(u32, usize, i64)> = segments
            .iter()
            .filter(|&&(_, rows)| rows < self.max_segment_rows)
            .map(|&(id, rows)| (tier(rows), rows, id))
            .collect();
        candidates.sort();
        candidates
            .chunk_by(|a, b| a.0 == b.0)
            .find(|same_tier| same_tier.len() >= factor)
            .map(|same_tier| same_tier[..factor].iter().map(|c| c.2).collect())
    }
}

/// What one merge did.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct MergeReport {
    pub merged_segments: Vec<i64>,
    pub new_segment: Option<i64>,
    /// Rows of tombstoned panoramas left out of the new segment.
    pub dead_rows: usize,
}

impl Gallery {
    /// Merges the segments the policy picks, if any: their live rows go into one new segment (with
    /// its graph) and they are retired in the same catalog transaction. Searches and adds go on
    /// meanwhile; they see the old segments until the new snapshot is swapped in.
    pub async fn merge_once(&self) -> anyhow::Result<Option<MergeReport>> {
        self.ensure_writable()?;
        let _seal = self.seal_lock.lock().await;
        let snapshot = self.snapshot();
        let live_rows = |s: &SealedSegment| s.owners.iter().filter(|(p, _)| snapshot.is_live(*p)).count();
        let sizes: Vec<(i64, usize)> = snapshot.segments().map(|s| (s.id, live_rows(s))).collect();
        let Some(picked) = self.merge_policy.pick(&sizes, self.seal_threshold) else { return Ok(None) };
        let segments: Vec<Arc<SealedSegment>> =
            picked.iter().filter_map(|id| snapshot.segments.get(id).cloned()).collect();
        let mut rows = Vec::new();
        let mut dead_rows = 0;
        for segment in &segments {
            for (row, &(panorama_id, window_index)) in segment.owners.iter().enumerate() {
                if snapshot.is_live(panorama_id) {
                    rows.push((panorama_id, window_index, segment.data.row(row)));
                } else {
                    dead_rows += 1;
                }
            }
        }
        let new_segment = if rows.is_empty() {
            self.retire_empty_segments(&picked).await?;
            None
        } else {
            Some(self.write_segment(&snapshot, rows, &picked).await?)
        };
        for segment in &segments {
            for file in &segment.files {
                super::remove_quietly(file);
            }
        }
        tracing::info!(merged = ?picked, ?new_segment, dead_rows, "segments merged");
        Ok(Some(MergeReport { merged_segments: picked, new_segment, dead_rows }))
    }

    /// Merges until the policy picks nothing; returns how many merges ran.
    pub async fn merge_until_settled(&self) -> anyhow::Result<usize> {
        let mut merges = 0;
        while self.merge_once().await?.is_some() {
            merges += 1;
        }
        Ok(merges)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const POLICY: MergePolicy = MergePolicy { merge_factor: 4, max_segment_rows: 1000 };

    #[test]
    fn a_full_tier_merges_its_smallest_segments_and_a_partial_one_waits() {
        assert_eq!(POLICY.pick(&[(1, 10), (2, 12), (3, 9)], 10), None, "three of tier 0 wait for a fourth");
        assert_eq!(POLICY.pick(&[(1, 10), (2, 12), (3, 9), (4, 39), (5, 11)], 10), Some(vec![3, 1, 5, 2]));
        // 40..159 rows are tier 1; three there and three in tier 0: nothing to do.
        assert_eq!(POLICY.pick(&[(1, 40), (2, 100), (3, 159), (4, 10), (5, 10), (6, 10)], 10), None);
        assert_eq!(POLICY.pick(&[(1, 40), (2, 100), (3, 159), (4, 45), (5, 10)], 10), Some(vec![1, 4, 2, 3]));
    }

    #[test]
    fn segments_at_the_size_cap_are_never_merged() {
        assert_eq!(POLICY.pick(&[(1, 1000), (2, 1000), (3, 2000), (4, 5000)], 10), None);
        assert_eq!(POLICY.pick(&[(1, 1000), (2, 999), (3, 999), (4, 999), (5, 999)], 10), Some(vec![2, 3, 4, 5]));
    }

    #[test]
    fn a_segment_emptied_by_deletes_is_tier_zero_and_merges_away() {
        assert_eq!(POLICY.pick(&[(1, 0), (2, 0), (3, 3), (4, 0)], 10), Some(vec![1, 2, 4, 3]));
    }

    /// Seals of 10 rows merged as the policy says: the segment count stays logarithmic, and each row
    /// is rewritten once per tier.
    #[test]
    fn sealing_and_merging_keeps_few_segments_and_rewrites_each_row_a_few_times() {
        let policy = MergePolicy { merge_factor: 4, max_segment_rows: usize::MAX };
        let mut segments: Vec<(i64, usize)> = Vec::new();
        let (mut next_id, mut rewritten, mut most) = (0, 0, 0);
        for _ in 0..1024 {
            next_id += 1;
            segments.push((next_id, 10));
            while let Some(picked) = policy.pick(&segments, 10) {
                let rows: usize = segments.iter().filter(|s| picked.contains(&s.0)).map(|s| s.1).sum();
                segments.retain(|s| !picked.contains(&s.0));
                next_id += 1;
                segments.push((next_id, rows));
                rewritten += rows;
            }
            most = most.max(segments.len());
        }
        assert_eq!(segments.iter().map(|s| s.1).sum::<usize>(), 10_240, "no row is lost");
        assert_eq!(segments, vec![(next_id, 10_240)], "4^5 seals end as one segment");
        assert_eq!(rewritten, 5 * 10_240, "each row rewritten once per tier (5 tiers)");
        assert!(most <= 16, "at most 3 segments wait per tier: {most}");
    }
}
