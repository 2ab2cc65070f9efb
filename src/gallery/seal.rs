//! Sealing: the head written into an immutable segment with its HNSW graph, published by one
//! catalog transaction that moves its rows over.

use std::collections::{BTreeMap, HashSet};
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;

use super::ann::AnnIndex;
use super::catalog::RowAssignment;
use super::segment::{Segment, SegmentWriter};
use super::snapshot::{HeadEntry, SealedSegment, Snapshot, WindowSpan};
use super::{Gallery, SEGMENTS, remove_quietly};
use crate::durable;
use crate::encoder::EncoderId;

impl Gallery {
    /// Writes the head into a new sealed segment with its graph. Returns the segment id, or None
    /// when the head was empty.
    pub async fn seal(&self) -> anyhow::Result<Option<i64>> {
        self.ensure_writable()?;
        let seal = self.seal_lock.lock().await;
        self.seal_holding(seal).await
    }

    /// Seals the head unless a seal or merge is running (it would wait for a merge of minutes):
    /// the head then stays searchable, exactly, and the next add seals it.
    pub(super) async fn seal_unless_busy(&self) -> anyhow::Result<Option<i64>> {
        match self.seal_lock.try_lock() {
            Ok(seal) => self.seal_holding(seal).await,
            Err(_) => Ok(None),
        }
    }

    async fn seal_holding(&self, _seal: tokio::sync::MutexGuard<'_, ()>) -> anyhow::Result<Option<i64>> {
        let snapshot = self.snapshot();
        let entries: Vec<Arc<HeadEntry>> = snapshot.head().cloned().collect();
        if entries.is_empty() {
            return Ok(None);
        }
        let mut sources = Vec::new();
        for entry in &entries {
            let panorama = snapshot.panorama(entry.panorama_id).context("head entry without a panorama")?;
            let windows = snapshot.windows_of(panorama)?;
            for (w, row) in windows.iter().zip(entry.rows()) {
                sources.push((entry.panorama_id, w.index, row.to_vec()));
            }
        }
        let id = self.write_segment(&snapshot, sources, &[]).await?;
        Ok(Some(id))
    }

    /// Writes `rows` (panorama, window index, descriptor; each panorama's windows together and in
    /// order) as a new segment with its graph, then publishes it and retires `retired`.
    pub(super) async fn write_segment(
        &self,
        snapshot: &Snapshot,
        rows: Vec<(i64, u32, Vec<f32>)>,
        retired: &[i64],
    ) -> anyhow::Result<i64> {
        let config = snapshot.config().clone();
        let dim = rows.first().map(|r| r.2.len()).unwrap_or(1);
        let (seg_rel, ann_rel) = self.next_segment_names(snapshot);
        let (seg_path, ann_path) = (self.dir.join(&seg_rel), self.dir.join(&ann_rel));
        let params = self.ann_params;
        let dtype = config.dtype;
        let encoder: EncoderId = config.encoder.clone();
        let files = [self.dir.join(&seg_rel), self.dir.join(&ann_rel)];
        let written = tokio::task::spawn_blocking(move || -> anyhow::Result<_> {
            crate::phase::mark("seal.segment_write");
            let mut writer = SegmentWriter::create(&seg_path, &encoder, dim, dtype)?;
            for (_, _, v) in &rows {
                writer.push(v)?;
            }
            writer.finish()?;
            let refs: Vec<&[f32]> = rows.iter().map(|r| r.2.as_slice()).collect();
            let started = std::time::Instant::now();
            let ann = if refs.is_empty() { None } else { Some(AnnIndex::build(&refs, params)?) };
            let build_s = started.elapsed().as_secs_f64();
            tracing::debug!(
                rows = refs.len(),
                build_s,
                inserts_per_s = refs.len() as f64 / build_s,
                "segment graph built"
            );
            if let Some(ann) = &ann {
                crate::phase::mark("seal.graph_write");
                ann.dump(&ann_path)?;
            }
            // Read back from disk: what start-up will check the files against.
            let file_sha = super::checksum::of_file(&seg_path)?;
            let ann_sha = ann.as_ref().map(|_| AnnIndex::checksum(&ann_path)).transpose()?;
            Ok((Segment::open(&seg_path)?, ann, rows, (file_sha, ann_sha)))
        })
        .await
        .context("the sealing thread panicked")
        .and_then(|written| written);
        let (segment, ann, rows, (file_sha, ann_sha)) = match written {
            Ok(written) => written,
            Err(err) => {
                // Nothing names these files yet: left behind, they would hold the space a full disk
                // needs back, and `verify` would report them.
                remove_segment_files(&files);
                return Err(err);
            }
        };
        let assignments: Vec<RowAssignment> = rows
            .iter()
            .enumerate()
            .map(|(row, (panorama_id, window_index, _))| RowAssignment {
                panorama_id: *panorama_id,
                window_index: *window_index,
                row: row as u32,
            })
            .collect();

        let _guard = self.write_lock.lock().await;
        // Tombstones whose rows all lived in the retired segments go with them.
        let moved: HashSet<i64> = rows.iter().map(|r| r.0).collect();
        let mut purged = Vec::new();
        if !retired.is_empty() {
            purged = self.catalog.tombstones_only_in(retired).await?;
            purged.retain(|p| !moved.contains(&p.id));
        }
        let purged_ids: Vec<i64> = purged.iter().map(|p| p.id).collect();
        crate::phase::mark("seal.catalog_commit");
        let ann_dir = ann.as_ref().map(|_| ann_rel.as_str());
        let segment_id = match self
            .catalog
            .publish_segment(&seg_rel, ann_dir, (&file_sha, ann_sha.as_deref()), &assignments, retired, &purged_ids)
            .await
        {
            Ok(id) => id,
            Err(err) => {
                drop((segment, ann));
                remove_segment_files(&files);
                return Err(err);
            }
        };

        let mut next = (*self.snapshot()).clone();
        let owners: Vec<(i64, u32)> = rows.iter().map(|r| (r.0, r.1)).collect();
        let mut first_rows: BTreeMap<i64, (u32, u32)> = BTreeMap::new();
        for (row, (panorama_id, _)) in owners.iter().enumerate() {
            let e = first_rows.entry(*panorama_id).or_insert((row as u32, 0));
            e.1 += 1;
        }
        for (panorama_id, (first_row, count)) in first_rows {
            next.head.entries.remove(&panorama_id);
            if let Some(record) = next.panoramas.get(panorama_id) {
                let mut record = (**record).clone();
                record.windows = WindowSpan::Segment { segment_id, first_row, count };
                next.panoramas.insert(Arc::new(record));
            }
        }
        for id in retired {
            next.segments.remove(id);
        }
        let files = files.to_vec();
        next.segments.insert(
            segment_id,
            Arc::new(SealedSegment {
                id: segment_id,
                data: Arc::new(segment),
                ann: ann.map(Arc::new),
                owners,
                files,
                checksums: (Some(file_sha), ann_sha),
            }),
        );
        self.current.store(Arc::new(next));
        drop(_guard);
        self.remove_unreferenced_images(&purged).await?;
        Ok(segment_id)
    }

    /// Retires segments that hold no live rows, purging the tombstones that had rows only there.
    pub(super) async fn retire_empty_segments(&self, retired: &[i64]) -> anyhow::Result<()> {
        let _guard = self.write_lock.lock().await;
        let dead = self.catalog.tombstones_only_in(retired).await?;
        self.catalog.retire_segments(retired, &dead.iter().map(|p| p.id).collect::<Vec<_>>()).await?;
        let mut next = (*self.snapshot()).clone();
        for id in retired {
            next.segments.remove(id);
        }
        self.current.store(Arc::new(next));
        drop(_guard);
        self.remove_unreferenced_images(&dead).await
    }

    /// File names for a new segment that no catalog row or file on disk uses yet.
    fn next_segment_names(&self, snapshot: &Snapshot) -> (String, String) {
        let mut n = snapshot.segments().map(|s| s.id).max().unwrap_or(0) + 1;
        loop {
            let (seg, ann) = (format!("{SEGMENTS}/seg-{n:06}.seg"), format!("{SEGMENTS}/seg-{n:06}.ann"));
            if !self.dir.join(&seg).exists() && !self.dir.join(&ann).exists() {
                return (seg, ann);
            }
            n += 1;
        }
    }
}

/// Removes a segment and its graph that no catalog row names, with their `.part` files.
pub(super) fn remove_segment_files(files: &[PathBuf]) {
    for file in files {
        remove_quietly(file);
        remove_quietly(&durable::part_path(file));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::synthetic::{self, ClusteredVectors};
    use crate::gallery::{Access, Dtype};

    /// A sealed head that was most of the catalog is handed back to the filesystem; a small one
    /// beside many live rows leaves its pages free, and the next head fills them.
    #[tokio::test]
    async fn a_seal_shrinks_the_catalog_only_where_the_head_was_most_of_it() {
        let dir = tempfile::tempdir().unwrap();
        let config = synthetic::gallery_config(64, Dtype::F32);
        let mut gallery = Gallery::open(dir.path(), Access::Write, Some(&config)).await.unwrap();
        gallery.set_seal_threshold(usize::MAX);
        let mut vectors = ClusteredVectors::new(3, 64, 40);
        synthetic::fill_gallery(&gallery, &mut vectors, 500, 0).await.unwrap();
        let (full, _) = gallery.catalog.page_counts().await.unwrap();
        gallery.seal().await.unwrap().unwrap();
        let (sealed, free) = gallery.catalog.page_counts().await.unwrap();
        assert!(sealed * 3 < full, "8,000 head windows sealed: {full} pages became {sealed}");
        assert!(free * 10 < sealed, "{free} of {sealed} pages left free after the vacuum");

        // Panorama p's image bytes are p's: the first 500 are duplicates, skipped; 4 are new.
        synthetic::fill_gallery(&gallery, &mut vectors, 504, 0).await.unwrap();
        let (small_head, _) = gallery.catalog.page_counts().await.unwrap();
        gallery.seal().await.unwrap().unwrap();
        let (after_small, free_small) = gallery.catalog.page_counts().await.unwrap();
        assert!(
            after_small >= small_head && free_small > 0,
            "a small seal keeps its pages free: {after_small} pages, {free_small} free"
        );
        synthetic::fill_gallery(&gallery, &mut vectors, 508, 0).await.unwrap();
        let (refilled, _) = gallery.catalog.page_counts().await.unwrap();
        assert!(refilled <= after_small + 2, "the next head reuses the free pages: {after_small} -> {refilled} pages");

        drop(gallery);
        let reopened = Gallery::open(dir.path(), Access::ReadOnly, None).await.unwrap();
        assert_eq!(reopened.snapshot().panorama_count(), 508);
    }
}
