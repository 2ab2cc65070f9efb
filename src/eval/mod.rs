//! Evaluation: ground truth for queries, Recall@N, and yaw errors.
//!
//! A query's positives are gallery panoramas named by id or external id, plus every panorama
//! within the positive distance (25 m) of the query's position when it has one. Recall@N counts a
//! query as found when any of its first N answers is a positive. Queries with no positive stay in
//! the denominator (the standard protocol), so they can only lower recall.

pub mod queries;
pub mod synthetic;

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use serde::Serialize;

use crate::gallery::Snapshot;
use crate::geo;

/// The paper's and Pitts250k's hit radius.
pub const DEFAULT_POSITIVE_DIST_M: f64 = 25.0;
pub const RECALL_AT: [usize; 4] = [1, 5, 10, 20];

/// One query photo and what counts as finding it.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct QueryTruth {
    pub file: PathBuf,
    pub panorama_ids: Vec<i64>,
    pub external_ids: Vec<String>,
    pub position: Option<(f64, f64)>,
    /// The view's centre yaw in its source panorama, when known.
    pub yaw_deg: Option<f64>,
}

impl QueryTruth {
    /// The gallery panoramas that count as right answers.
    pub fn positives(&self, snapshot: &Snapshot, positive_dist_m: f64) -> HashSet<i64> {
        let mut out: HashSet<i64> = self.panorama_ids.iter().copied().filter(|id| snapshot.is_live(*id)).collect();
        for p in snapshot.panoramas() {
            let named = p.external_id.as_ref().is_some_and(|e| self.external_ids.contains(e));
            let near =
                matches!((self.position, p.position), (Some(a), Some(b)) if geo::haversine_m(a, b) <= positive_dist_m);
            if named || near {
                out.insert(p.id);
            }
        }
        out
    }
}

/// Reads a query CSV: `file` and any of `panorama_id`, `positives` (ids joined by `;`),
/// `external_id`, `lat`+`lon`, plus an optional `yaw_deg`. `file` is relative to the CSV.
pub fn read_queries(path: &Path) -> anyhow::Result<Vec<QueryTruth>> {
    let dir = path.parent().unwrap_or(Path::new("."));
    let mut reader = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_path(path)
        .with_context(|| format!("opening {}", path.display()))?;
    let headers = reader.headers()?.clone();
    let col = |name: &str| headers.iter().position(|h| h == name);
    let file_col = col("file").with_context(|| format!("{} has no `file` column", path.display()))?;
    let (id_col, pos_col, ext_col, lat_col, lon_col, yaw_col) =
        (col("panorama_id"), col("positives"), col("external_id"), col("lat"), col("lon"), col("yaw_deg"));
    if id_col.is_none() && pos_col.is_none() && ext_col.is_none() && lat_col.is_none() {
        bail!("{} needs a panorama_id, positives, external_id or lat/lon column", path.display());
    }
    let mut out = Vec::new();
    for (n, record) in reader.records().enumerate() {
        let record = record?;
        let line = n + 2;
        let get = |c: Option<usize>| c.and_then(|c| record.get(c)).filter(|v| !v.is_empty());
        let float = |c: Option<usize>| -> anyhow::Result<Option<f64>> {
            get(c)
                .map(|v| v.parse::<f64>().with_context(|| format!("{} line {line}: {v:?}", path.display())))
                .transpose()
        };
        let mut ids = Vec::new();
        for text in get(id_col).into_iter().chain(get(pos_col).into_iter().flat_map(|p| p.split(';'))) {
            ids.push(
                text.trim().parse::<i64>().with_context(|| format!("{} line {line}: id {text:?}", path.display()))?,
            );
        }
        let position = match (float(lat_col)?, float(lon_col)?) {
            (Some(lat), Some(lon)) => Some((lat, lon)),
            _ => None,
        };
        out.push(QueryTruth {
            file: dir.join(get(Some(file_col)).with_context(|| format!("{} line {line}: no file", path.display()))?),
            panorama_ids: ids,
            external_ids: get(ext_col).map(|e| vec![e.to_owned()]).unwrap_or_default(),
            position,
            yaw_deg: float(yaw_col)?,
        });
    }
    Ok(out)
}

/// For each query, whether each ranked answer is a positive; then Recall@N over all queries.
pub fn recall_at(hits: &[Vec<bool>], ns: &[usize]) -> Vec<f64> {
    ns.iter()
        .map(|&n| {
            let found = hits.iter().filter(|ranked| ranked.iter().take(n).any(|&h| h)).count();
            if hits.is_empty() { 0.0 } else { found as f64 / hits.len() as f64 }
        })
        .collect()
}

/// The absolute angular difference in degrees, in [0, 180].
pub fn yaw_error_deg(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(360.0);
    d.min(360.0 - d)
}

/// The q-quantile (0..=1) of `values` by nearest rank; None when empty.
pub fn quantile(values: &[f64], q: f64) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    let rank = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    Some(sorted[rank - 1])
}

/// A summary of one evaluation run.
#[derive(Debug, Clone, Serialize)]
pub struct EvalSummary {
    pub queries: usize,
    pub queries_without_positives: usize,
    pub recall_at: Vec<(usize, f64)>,
    pub yaw_error_median_deg: Option<f64>,
    pub yaw_error_p90_deg: Option<f64>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recall_counts_the_first_hit_within_n() {
        let hits = vec![vec![true, false], vec![false, true], vec![false, false]];
        assert_eq!(recall_at(&hits, &[1, 2, 5]), vec![1.0 / 3.0, 2.0 / 3.0, 2.0 / 3.0]);
    }

    #[test]
    fn queries_without_positives_stay_in_the_denominator() {
        // The second query has no positive at all: its ranked list can never hit.
        let hits = vec![vec![true], vec![false, false, false]];
        assert_eq!(recall_at(&hits, &[1, 20]), vec![0.5, 0.5]);
        assert_eq!(recall_at(&[], &[1]), vec![0.0]);
    }

    #[test]
    fn duplicate_positives_count_once() {
        // Two positives in the top 5 still make one found query.
        let hits = vec![vec![true, true, false], vec![false, false, false]];
        assert_eq!(recall_at(&hits, &[5]), vec![0.5]);
    }

    #[test]
    fn yaw_errors_wrap_around() {
        assert!((yaw_error_deg(350.0, 10.0) - 20.0).abs() < 1e-9);
        assert!((yaw_error_deg(10.0, 350.0) - 20.0).abs() < 1e-9);
        assert!((yaw_error_deg(90.0, 270.0) - 180.0).abs() < 1e-9);
        assert_eq!(yaw_error_deg(5.0, 5.0), 0.0);
    }

    #[test]
    fn quantiles_by_nearest_rank() {
        let v = [5.0, 1.0, 3.0, 2.0, 4.0];
        assert_eq!(quantile(&v, 0.5), Some(3.0));
        assert_eq!(quantile(&v, 0.9), Some(5.0));
        assert_eq!(quantile(&[], 0.5), None);
    }

    #[test]
    fn the_25_m_radius_decides_positives_by_distance() {
        // 0.0002° of latitude is about 22 m, 0.0003° about 33 m.
        let q = (48.0, 7.0);
        assert!(geo::haversine_m(q, (48.0002, 7.0)) <= DEFAULT_POSITIVE_DIST_M);
        assert!(geo::haversine_m(q, (48.0003, 7.0)) > DEFAULT_POSITIVE_DIST_M);
    }
}
