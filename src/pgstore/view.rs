//! The Postgres store's read view: the live panoramas' metadata held in memory (as the embedded
//! snapshot holds it), and the descriptors left in the database, asked per search.
//!
//! `StoreView`'s reads are synchronous (search runs on the encode pool and on rayon, not on the
//! async runtime), so a read that goes to the database waits for it here: from a plain thread it
//! runs the query on the store's runtime; on a runtime worker it first hands that worker's other
//! tasks away (`block_in_place`), so no runtime thread ever sits blocked on a round trip. A
//! current-thread runtime has no worker to hand them to, and such a read is an error.

use std::collections::{HashMap, HashSet};
use std::future::Future;
use std::sync::Arc;

use anyhow::{Context, bail};
use sqlx::PgPool;
use tokio::runtime::{Handle, RuntimeFlavor};

use super::ann::AnnIndex;
use crate::gallery::{BBox, GalleryConfig, LivePanoramas, LocalFeatureView, LocalLayout, PanoramaRecord, StoreView};

/// One consistent view of a Postgres gallery's metadata, as of `generation`.
#[derive(Clone)]
pub struct PgView {
    pub(super) config: Arc<GalleryConfig>,
    pub(super) panoramas: LivePanoramas,
    pub(super) dim: Option<usize>,
    /// What the stored local features are, once a layout was set.
    pub(super) local: Option<LocalLayout>,
    /// The store's write counter this view reflects.
    pub(super) generation: i64,
    pub(super) pool: PgPool,
    pub(super) runtime: Handle,
}

impl PgView {
    /// Runs `query` to completion from a synchronous read (see the module doc).
    fn wait<T>(&self, query: impl Future<Output = anyhow::Result<T>>) -> anyhow::Result<T> {
        match Handle::try_current() {
            Err(_) => self.runtime.block_on(query),
            Ok(current) if current.runtime_flavor() == RuntimeFlavor::MultiThread => {
                tokio::task::block_in_place(|| current.block_on(query))
            }
            Ok(_) => bail!("a Postgres gallery read cannot wait on a current-thread runtime; run the search off it"),
        }
    }

    /// The write counter this view reflects.
    pub fn generation(&self) -> i64 {
        self.generation
    }
}

impl LocalFeatureView for PgView {
    fn local_layout(&self) -> Option<&LocalLayout> {
        self.local.as_ref()
    }

    /// One query for every window asked, each read with substring() (the blobs are stored
    /// uncompressed, so only the window's own pages are read).
    fn local_windows(&self, wanted: &[(&PanoramaRecord, u32)]) -> anyhow::Result<Vec<Option<Vec<i8>>>> {
        let Some(layout) = &self.local else { return Ok(vec![None; wanted.len()]) };
        if wanted.is_empty() {
            return Ok(Vec::new());
        }
        let ids: Vec<i64> = wanted.iter().map(|(p, _)| p.id).collect();
        let starts: Vec<i32> = wanted
            .iter()
            .map(|&(_, index)| i32::try_from(layout.window_range(index).start + 1))
            .collect::<Result<_, _>>()?;
        let length = i32::try_from(layout.window_bytes())?;
        let rows: Vec<(i32, Vec<u8>)> = self.wait(async {
            sqlx::query_as(
                "SELECT w.ord::int, substring(f.blob FROM w.start FOR $3) FROM \
                 unnest($1::bigint[], $2::int[]) WITH ORDINALITY AS w(id, start, ord) \
                 JOIN local_features f ON f.panorama_id = w.id",
            )
            .bind(&ids)
            .bind(&starts)
            .bind(length)
            .fetch_all(&self.pool)
            .await
            .context("the Postgres gallery's local features")
        })?;
        let mut out = vec![None; wanted.len()];
        for (ord, bytes) in rows {
            // A window past the blob's end reads short: none stored for it.
            if let Some(slot) = out.get_mut((ord - 1) as usize)
                && bytes.len() == layout.window_bytes()
            {
                *slot = Some(crate::gallery::local_values(&bytes));
            }
        }
        Ok(out)
    }

    fn local_blob(&self, panorama: &PanoramaRecord) -> anyhow::Result<Option<Vec<u8>>> {
        self.wait(async {
            sqlx::query_scalar("SELECT blob FROM local_features WHERE panorama_id = $1")
                .bind(panorama.id)
                .fetch_optional(&self.pool)
                .await
                .context("the Postgres gallery's local features")
        })
    }
}

impl StoreView for PgView {
    fn config(&self) -> &GalleryConfig {
        &self.config
    }

    fn dim(&self) -> Option<usize> {
        self.dim
    }

    fn panorama(&self, id: i64) -> Option<&Arc<PanoramaRecord>> {
        self.panoramas.get(id)
    }

    fn panoramas(&self) -> Box<dyn Iterator<Item = &Arc<PanoramaRecord>> + '_> {
        Box::new(self.panoramas.iter())
    }

    fn panorama_count(&self) -> usize {
        self.panoramas.len()
    }

    fn live_window_count(&self) -> usize {
        self.panoramas.window_count()
    }

    fn panoramas_in(&self, bbox: Option<BBox>, limit: usize) -> Vec<&Arc<PanoramaRecord>> {
        self.panoramas.listed(bbox, limit)
    }

    fn panoramas_near(&self, center: (f64, f64), radius_m: f64) -> Vec<&Arc<PanoramaRecord>> {
        self.panoramas.near(center, radius_m)
    }

    fn candidates(&self, query: &[f32], k: usize, ef: usize) -> anyhow::Result<Vec<&Arc<PanoramaRecord>>> {
        let Some(dim) = self.dim else { return Ok(Vec::new()) };
        if self.panoramas.is_empty() || k == 0 {
            return Ok(Vec::new());
        }
        let index = AnnIndex::for_dim(dim);
        let sql = index.candidates_sql(dim);
        let owners: Vec<i64> = self.wait(async {
            let mut tx = self.pool.begin().await?;
            // Per query, inside its own transaction: the breadth the caller asked for, and iterative
            // scans, so rows filtered out (deleted windows not yet vacuumed) do not cut the answer short.
            sqlx::query(&format!("SET LOCAL hnsw.ef_search = {}", index.ef_search(k, ef))).execute(&mut *tx).await?;
            sqlx::query("SET LOCAL hnsw.iterative_scan = relaxed_order").execute(&mut *tx).await?;
            // This query is the ANN step: the planner would rather scan every row of a small table,
            // which at 12,288-d (sign bits, the vectors detoasted row by row) took 0.62 s a query
            // against 0.06 s through the index on 4,000 windows (docs/BENCHMARKS.md).
            sqlx::query("SET LOCAL enable_seqscan = off").execute(&mut *tx).await?;
            let owners = sqlx::query_scalar(&sql)
                .bind(query)
                .bind(k as i64)
                .bind(index.scanned_rows(k, ef) as i64)
                .fetch_all(&mut *tx)
                .await
                .context("the Postgres gallery's nearest windows")?;
            tx.commit().await?;
            Ok(owners)
        })?;
        let ids: HashSet<i64> = owners.into_iter().collect();
        let mut found: Vec<_> = ids.into_iter().filter_map(|id| self.panoramas.get(id)).collect();
        found.sort_by_key(|p| p.id);
        Ok(found)
    }

    fn window_scores(&self, panoramas: &[&Arc<PanoramaRecord>], query: &[f32]) -> anyhow::Result<Vec<Vec<f32>>> {
        if panoramas.is_empty() {
            return Ok(Vec::new());
        }
        let ids: Vec<i64> = panoramas.iter().map(|p| p.id).collect();
        let rows: Vec<(i64, i32, f64)> = self.wait(async {
            sqlx::query_as(
                "SELECT panorama_id, window_index, -(embedding <#> $1::real[]::vector) FROM windows \
                 WHERE panorama_id = ANY($2)",
            )
            .bind(query)
            .bind(&ids)
            .fetch_all(&self.pool)
            .await
            .context("the Postgres gallery's window scores")
        })?;
        let rows = rows.into_iter().map(|(id, window, score)| (id, window, score as f32));
        let mut scores = in_window_order(panoramas, rows);
        // A panorama whose windows are gone (deleted since this view) has none to score.
        Ok(ids.iter().map(|id| scores.remove(id).unwrap_or_default()).collect())
    }

    fn window_descriptors(&self, panoramas: &[&Arc<PanoramaRecord>]) -> anyhow::Result<Vec<Vec<Vec<f32>>>> {
        if panoramas.is_empty() {
            return Ok(Vec::new());
        }
        let ids: Vec<i64> = panoramas.iter().map(|p| p.id).collect();
        let rows: Vec<(i64, i32, Vec<f32>)> = self.wait(async {
            sqlx::query_as(
                "SELECT panorama_id, window_index, embedding::real[] FROM windows WHERE panorama_id = ANY($1)",
            )
            .bind(&ids)
            .fetch_all(&self.pool)
            .await
            .context("the Postgres gallery's window descriptors")
        })?;
        let mut found = in_window_order(panoramas, rows);
        ids.iter()
            .map(|id| {
                found.remove(id).with_context(|| {
                    format!(
                        "panorama {id}: some of its windows are not in the Postgres gallery (deleted since this view?)"
                    )
                })
            })
            .collect()
    }
}

/// Each panorama's rows in window order, ascending `window_index` (as its plan lists them; a partial
/// panorama's indexes skip the windows it lacks, so an index is not a position), for the panoramas
/// given whose rows are all there: one with rows missing (deleted since this view) is left out.
fn in_window_order<T>(
    panoramas: &[&Arc<PanoramaRecord>],
    rows: impl IntoIterator<Item = (i64, i32, T)>,
) -> HashMap<i64, Vec<T>> {
    let mut by_panorama: HashMap<i64, Vec<(i32, T)>> = HashMap::new();
    for (id, window, value) in rows {
        by_panorama.entry(id).or_default().push((window, value));
    }
    panoramas
        .iter()
        .filter_map(|p| {
            let mut rows = by_panorama.remove(&p.id)?;
            if rows.len() != p.windows.count() as usize {
                return None;
            }
            rows.sort_unstable_by_key(|(window, _)| *window);
            Some((p.id, rows.into_iter().map(|(_, value)| value).collect()))
        })
        .collect()
}
