//! Verification and statistics: everything the catalog promises checked against the files.

use std::fs;
use std::path::Path;

use serde::Serialize;

use super::segment::Dtype;
use super::snapshot::WindowSpan;
use super::{CATALOG, Gallery, IMAGES, SEGMENTS, TABLES};

impl Gallery {
    /// Counts and sizes, from the current snapshot and the files on disk.
    pub async fn stats(&self) -> anyhow::Result<GalleryStats> {
        let snapshot = self.snapshot();
        let rows = self.catalog.panoramas().await?;
        let sealed_rows: usize = snapshot.segments().map(|s| s.data.len()).sum();
        let head_windows: usize = snapshot.head().map(|h| h.values.len() / h.dim.max(1)).sum();
        let mut bytes = DiskBytes::default();
        for entry in fs::read_dir(&self.dir)? {
            let path = entry?.path();
            let name = path.file_name().and_then(|n| n.to_str()).unwrap_or_default().to_owned();
            if name.starts_with(CATALOG) {
                bytes.catalog += tree_size(&path);
            }
        }
        for s in snapshot.segments() {
            bytes.segments += s.files.first().map(|f| tree_size(f)).unwrap_or(0);
            bytes.ann += s.files.iter().skip(1).map(|f| tree_size(f)).sum::<u64>();
        }
        bytes.images = tree_size(&self.dir.join(IMAGES));
        bytes.tables = tree_size(&self.dir.join(TABLES));
        let windows = snapshot.live_window_count();
        Ok(GalleryStats {
            encoder: snapshot.config().encoder.0.clone(),
            windows_config: snapshot.config().windows.clone(),
            dtype: snapshot.config().dtype,
            panoramas: snapshot.panorama_count(),
            tombstones: rows.iter().filter(|p| p.state == "deleted").count(),
            windows,
            head_windows,
            sealed_rows,
            dead_rows: snapshot.segments().map(|s| s.owners.iter().filter(|o| !snapshot.is_live(o.0)).count()).sum(),
            segments: snapshot.segments().count(),
            bytes_per_window: (bytes.segments + bytes.ann) as f64 / sealed_rows.max(1) as f64,
            bytes,
        })
    }

    /// Checks everything the catalog promises against the files; returns the problems found.
    pub async fn verify(&self) -> anyhow::Result<Vec<String>> {
        let snapshot = self.snapshot();
        let mut problems = self.catalog.integrity_check().await?;
        let config = snapshot.config();
        for p in snapshot.panoramas() {
            let planned = config.windows.plan_covering(p.width, p.height, p.coverage).map(|w| w.len()).unwrap_or(0);
            if planned != p.windows.count() as usize {
                problems.push(format!("panorama {}: {} windows, the plan has {planned}", p.id, p.windows.count()));
            }
            let path = self.image_path(p);
            match crate::sha256::file(&path) {
                Ok(sha) if sha == p.image_sha256 => {}
                Ok(sha) => problems.push(format!("panorama {}: image {} has sha256 {sha}", p.id, path.display())),
                Err(err) => problems.push(format!("panorama {}: {err:#}", p.id)),
            }
        }
        for s in snapshot.segments() {
            if s.data.encoder() != &config.encoder {
                problems.push(format!("segment {}: encoder {} differs from the gallery's", s.id, s.data.encoder()));
            }
            if s.data.dtype() != config.dtype {
                problems.push(format!("segment {}: dtype {:?} differs from the gallery's", s.id, s.data.dtype()));
            }
            match &s.ann {
                Some(ann) if ann.len() != s.data.len() => {
                    problems.push(format!("segment {}: graph has {} nodes for {} rows", s.id, ann.len(), s.data.len()))
                }
                None if !s.data.is_empty() => problems.push(format!("segment {}: no graph", s.id)),
                _ => {}
            }
            for (row, (panorama, _)) in s.owners.iter().enumerate() {
                if let Some(p) = snapshot.panorama(*panorama)
                    && !matches!(p.windows, WindowSpan::Segment { segment_id, .. } if segment_id == s.id)
                {
                    problems.push(format!("segment {} row {row}: owned by panorama {panorama} stored elsewhere", s.id));
                }
            }
        }
        // The files may have changed since they were checked at open.
        for row in self.catalog.segments().await? {
            if let Err(damage) = super::repair::check_segment(&self.dir, &row, &config.encoder) {
                problems.push(format!("{:#}", damage.error(&self.dir)));
            }
        }
        for entry in fs::read_dir(self.dir.join(SEGMENTS))? {
            let path = entry?.path();
            if !snapshot.segments().any(|s| s.files.contains(&path)) {
                problems
                    .push(format!("{} is not in the catalog (a crash leftover; a writer sweeps it)", path.display()));
            }
        }
        Ok(problems)
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct GalleryStats {
    pub encoder: String,
    pub windows_config: crate::windows::WindowConfig,
    pub dtype: Dtype,
    pub panoramas: usize,
    pub tombstones: usize,
    /// Windows of live panoramas.
    pub windows: usize,
    pub head_windows: usize,
    pub sealed_rows: usize,
    /// Sealed rows of tombstoned panoramas, reclaimed by compaction.
    pub dead_rows: usize,
    pub segments: usize,
    pub bytes: DiskBytes,
    /// Segment plus graph bytes on disk per sealed row.
    pub bytes_per_window: f64,
}

#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct DiskBytes {
    pub catalog: u64,
    pub segments: u64,
    pub ann: u64,
    pub images: u64,
    /// The vocabulary and whitening or head the gallery carries (`encoder::tables`).
    pub tables: u64,
}

fn tree_size(path: &Path) -> u64 {
    match fs::metadata(path) {
        Ok(m) if m.is_dir() => fs::read_dir(path)
            .map(|entries| entries.filter_map(|e| e.ok()).map(|e| tree_size(&e.path())).sum())
            .unwrap_or(0),
        Ok(m) => m.len(),
        Err(_) => 0,
    }
}
