//! Evaluation: ground truth for queries, Recall@N, yaw errors, and a run over a query set.
//!
//! A query's positives are gallery panoramas named by id or external id, plus every panorama
//! within the positive distance (25 m) of the query's position when it has one (place-level).
//! The query's *own* panoramas are only the named ones (panorama-level). Recall@N counts a query
//! as found when any of its first N answers is a positive. Queries with no positive stay in the
//! denominator (the standard protocol), so they can only lower recall.
//!
//! A query may also exclude panoramas (the `neighbour` protocol excludes the panorama its view was
//! rendered from): they are removed from its ranked answers before recall is computed, and are
//! never its positives, so the query is found only through the *other* panoramas of its place.

pub mod predictions;
pub mod queries;
pub mod query_set;
pub mod report;
pub mod synthetic;

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use serde::Serialize;

use crate::csv_table::CsvTable;
use crate::encoder::{Encoder, preprocess};
use crate::gallery::{PanoramaRecord, StoreView};
use crate::geo::{self, UtmZone};
use crate::indexer::sources;
use crate::progress::{Progress, Unit};
use crate::rerank::{self, Reranked, Reranker};
use crate::search::{self, SearchParams};
use crate::windows::Window;

/// The paper's and Pitts250k's hit radius.
pub const DEFAULT_POSITIVE_DIST_M: f64 = 25.0;
pub const RECALL_AT: [usize; 4] = [1, 5, 10, 20];
/// The Pitts250k-P2E query folder inside a split folder.
pub const PITTS_QUERIES: &str = "queries_split";

/// One query photo and what counts as finding it.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct QueryTruth {
    pub file: PathBuf,
    pub panorama_ids: Vec<i64>,
    pub external_ids: Vec<String>,
    pub position: Option<(f64, f64)>,
    /// The view's centre yaw in its source panorama, when known.
    pub yaw_deg: Option<f64>,
    /// Panoramas taken out of the ranking, by id or external id (the `exclude` column).
    pub excluded_ids: Vec<i64>,
    pub excluded_external_ids: Vec<String>,
    /// The protocol that made the query (the `protocol` column), when the file says.
    pub protocol: Option<String>,
}

impl QueryTruth {
    /// The gallery panoramas that count as right answers (place-level when a position is known).
    pub fn positives(&self, snapshot: &dyn StoreView, positive_dist_m: f64) -> HashSet<i64> {
        self.positives_among(snapshot.panoramas().map(|p| &**p), positive_dist_m)
    }

    /// The gallery panoramas the query names by id or external id (panorama-level).
    pub fn own_panoramas(&self, snapshot: &dyn StoreView) -> HashSet<i64> {
        self.positives_among(snapshot.panoramas().map(|p| &**p), f64::NEG_INFINITY)
    }

    /// Which of `panoramas` are named by the query or lie within `positive_dist_m` of it
    /// (inclusive); a negative distance keeps only the named ones. An excluded panorama is never
    /// a positive, even when it is named or near.
    pub fn positives_among<'a>(
        &self,
        panoramas: impl IntoIterator<Item = &'a PanoramaRecord>,
        positive_dist_m: f64,
    ) -> HashSet<i64> {
        panoramas
            .into_iter()
            .filter(|p| {
                let named = self.panorama_ids.contains(&p.id)
                    || p.external_id.as_ref().is_some_and(|e| self.external_ids.contains(e));
                let near = matches!((self.position, p.position),
                    (Some(a), Some(b)) if geo::haversine_m(a, b) <= positive_dist_m);
                (named || near) && !self.excludes(p)
            })
            .map(|p| p.id)
            .collect()
    }

    /// Whether the query takes `p` out of its ranking.
    pub fn excludes(&self, p: &PanoramaRecord) -> bool {
        self.excluded_ids.contains(&p.id)
            || p.external_id.as_ref().is_some_and(|e| self.excluded_external_ids.contains(e))
    }

    /// The gallery panoramas the query takes out of its ranking.
    pub fn excluded(&self, snapshot: &dyn StoreView) -> HashSet<i64> {
        self.excluded_among(snapshot.panoramas().map(|p| &**p))
    }

    pub fn excluded_among<'a>(&self, panoramas: impl IntoIterator<Item = &'a PanoramaRecord>) -> HashSet<i64> {
        if self.excluded_ids.is_empty() && self.excluded_external_ids.is_empty() {
            return HashSet::new();
        }
        panoramas.into_iter().filter(|p| self.excludes(p)).map(|p| p.id).collect()
    }

    /// Whether the query names a panorama at all (otherwise only its position can decide).
    pub fn names_a_panorama(&self) -> bool {
        !self.panorama_ids.is_empty() || !self.external_ids.is_empty()
    }
}

/// Reads queries from a CSV (see [`read_queries`]) or a Pitts250k-P2E split folder (see
/// [`read_pitts_queries`]).
pub fn load_queries(path: &Path, utm_zone: Option<UtmZone>) -> anyhow::Result<Vec<QueryTruth>> {
    if path.is_dir() { read_pitts_queries(path, utm_zone) } else { read_queries(path) }
}

/// Reads a Pitts250k-P2E query folder (`queries_split`, or a split folder holding one): every
/// `@easting@northing@zone@band@...@.jpg` is a query positioned by its name, so its positives are
/// the panoramas within the positive distance. The zone comes from the names or `utm_zone`.
pub fn read_pitts_queries(dir: &Path, utm_zone: Option<UtmZone>) -> anyhow::Result<Vec<QueryTruth>> {
    let dir = if dir.join(PITTS_QUERIES).is_dir() { dir.join(PITTS_QUERIES) } else { dir.to_path_buf() };
    // The gallery's parser: the same names, the same UTM conversion.
    Ok(sources::read_pitts_folder(&dir, utm_zone)?
        .into_iter()
        .map(|s| QueryTruth { file: s.path, position: s.meta.position, ..Default::default() })
        .collect())
}

/// Reads a query CSV: `file` and any of `panorama_id`, `positives` (joined by `;`), `external_id`,
/// `lat`+`lon`, plus an optional `yaw_deg`, `exclude` (joined by `;`) and `protocol`. In
/// `positives` and `exclude` an integer is a gallery id and anything else an external id. `file`
/// is relative to the CSV.
pub fn read_queries(path: &Path) -> anyhow::Result<Vec<QueryTruth>> {
    let dir = path.parent().unwrap_or(Path::new("."));
    let mut table = CsvTable::open(path)?;
    let col = |name: &str| table.column(name, &[]);
    let file_col = col("file").with_context(|| format!("{} has no `file` column", path.display()))?;
    let (id_col, pos_col, ext_col, yaw_col) =
        (col("panorama_id"), col("positives"), col("external_id"), col("yaw_deg"));
    let (exclude_col, protocol_col) = (col("exclude"), col("protocol"));
    let position_cols = table.position_columns()?;
    if id_col.is_none() && pos_col.is_none() && ext_col.is_none() && position_cols.is_none() {
        bail!("{} needs a panorama_id, positives, external_id or lat/lon column", path.display());
    }
    let mut out = Vec::new();
    // A query list is written by a tool or by hand for one run: its first bad row stops the run,
    // rather than quietly evaluating fewer queries.
    while let Some(row) = table.next_row()? {
        let row = row.map_err(|bad| anyhow::anyhow!("{} line {}: {}", path.display(), bad.line, bad.error))?;
        let at_line = || format!("{} line {}", path.display(), row.line);
        let mut ids = Vec::new();
        if let Some(text) = row.text(id_col) {
            ids.push(text.parse::<i64>().with_context(|| format!("{}: id {text:?}", at_line()))?);
        }
        let (positive_ids, positive_external) = split_names(row.text(pos_col));
        ids.extend(positive_ids);
        let mut external_ids: Vec<String> = row.text(ext_col).map(|e| vec![e.to_owned()]).unwrap_or_default();
        external_ids.extend(positive_external);
        let (excluded_ids, excluded_external_ids) = split_names(row.text(exclude_col));
        out.push(QueryTruth {
            file: dir.join(row.text(Some(file_col)).with_context(|| format!("{}: no file", at_line()))?),
            panorama_ids: ids,
            external_ids,
            position: row.position(position_cols).with_context(at_line)?,
            yaw_deg: row.number(yaw_col, "yaw_deg").with_context(at_line)?,
            excluded_ids,
            excluded_external_ids,
            protocol: row.text(protocol_col).map(str::to_owned),
        });
    }
    Ok(out)
}

/// A `;`-joined list of panoramas: integers are gallery ids, anything else external ids.
fn split_names(list: Option<&str>) -> (Vec<i64>, Vec<String>) {
    let (mut ids, mut external) = (Vec::new(), Vec::new());
    for name in list.into_iter().flat_map(|l| l.split(';')).map(str::trim).filter(|n| !n.is_empty()) {
        match name.parse::<i64>() {
            Ok(id) => ids.push(id),
            Err(_) => external.push(name.to_owned()),
        }
    }
    (ids, external)
}

/// The ranked `items` without the `excluded` panoramas, cut to `top_n`. Search is asked for
/// `top_n` plus the number excluded, so the cut still leaves `top_n` answers when there are
/// enough panoramas.
pub fn without_excluded<T>(mut items: Vec<T>, id: impl Fn(&T) -> i64, excluded: &HashSet<i64>, top_n: usize) -> Vec<T> {
    items.retain(|item| !excluded.contains(&id(item)));
    items.truncate(top_n);
    items
}

/// Ranks `items` as search does: by score, highest first, ties broken by the lower panorama id,
/// and each panorama only once (its best entry), so a duplicate cannot push another answer out.
pub fn rank_unique<T>(mut items: Vec<T>, id: impl Fn(&T) -> i64, score: impl Fn(&T) -> f32) -> Vec<T> {
    items.sort_by(|a, b| score(b).total_cmp(&score(a)).then(id(a).cmp(&id(b))));
    let mut seen = HashSet::new();
    items.retain(|item| seen.insert(id(item)));
    items
}

/// Whether each answer of a scored list `(panorama id, score)` is a positive, in rank order.
pub fn hit_flags(scored: &[(i64, f32)], positives: &HashSet<i64>) -> Vec<bool> {
    rank_unique(scored.to_vec(), |s| s.0, |s| s.1).iter().map(|(id, _)| positives.contains(id)).collect()
}

/// The 1-based rank of the first positive, if any.
pub fn first_hit(flags: &[bool]) -> Option<usize> {
    flags.iter().position(|&h| h).map(|i| i + 1)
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

/// One ranked answer to a query.
#[derive(Debug, Clone, Serialize)]
pub struct Answer {
    pub rank: usize,
    pub panorama_id: i64,
    pub external_id: Option<String>,
    pub score: f32,
    /// Verified local matches, when the answer was re-ranked (see `rerank`).
    pub inliers: Option<usize>,
    /// What the order follows: `score`, plus the weighted verified share when re-ranked.
    pub rank_score: f32,
    /// The best window of the panorama, which scored it.
    pub window: Window,
    /// The refined yaw estimate in the panorama.
    pub yaw_deg: f64,
    /// A place-level positive.
    pub positive: bool,
    /// The query's own (named) panorama.
    pub own: bool,
    /// From the query's position, when both are known.
    pub distance_m: Option<f64>,
}

/// Per-query times in milliseconds.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct QueryTiming {
    pub encode: f64,
    pub exact_search: f64,
    pub ann: f64,
    pub rescore: f64,
    /// Re-ranking by local matches (0 when off).
    pub rerank: f64,
}

/// Everything measured for one query.
#[derive(Debug, Clone, Serialize)]
pub struct QueryOutcome {
    pub file: PathBuf,
    pub position: Option<(f64, f64)>,
    pub true_yaw_deg: Option<f64>,
    /// Place-level positives, by id.
    pub positives: Vec<i64>,
    /// Panoramas removed from the answers, by id.
    pub excluded: Vec<i64>,
    pub protocol: Option<String>,
    pub names_a_panorama: bool,
    pub answers: Vec<Answer>,
    /// Rank of the first positive among the answers.
    pub found_at: Option<usize>,
    /// Rank of the query's own panorama among the answers.
    pub own_found_at: Option<usize>,
    /// |yaw error| when the top answer is the query's own panorama and the true yaw is known.
    pub yaw_error_deg: Option<f64>,
    /// Whether ANN's top 10 equals brute force's (None when only one of them ran).
    pub ann_equals_exact: Option<bool>,
    pub timing_ms: QueryTiming,
    /// Why the query's photo could not be read (then it has no answers: a miss).
    pub unreadable: Option<String>,
}

#[derive(Debug, Clone, Copy)]
pub struct EvalOptions {
    pub positive_dist_m: f64,
    /// How answers are ranked; `exact` ranks by brute force only, otherwise ANN ranks and brute
    /// force runs beside it to measure their agreement, unless `ann_only`.
    pub search: SearchParams,
    /// ANN without the brute force beside it: that reads every window per query, which over
    /// Postgres at 12,288-d took 2.2 s a query on 14,400 windows, 5x the ANN search and re-score.
    pub ann_only: bool,
    /// Show the run's progress on stderr (`panoloc eval`).
    pub progress: bool,
}

impl Default for EvalOptions {
    fn default() -> Self {
        let top_n = *RECALL_AT.iter().max().expect("non-empty");
        Self {
            positive_dist_m: DEFAULT_POSITIVE_DIST_M,
            search: SearchParams { top_n, ..Default::default() },
            ann_only: false,
            progress: false,
        }
    }
}

/// Encodes and searches every query against `snapshot`, in order, and with a `reranker` re-ranks
/// the top K as `localize` does (all K answers are then kept, so K and the weight can be
/// studied from the predictions).
pub fn evaluate(
    snapshot: &dyn StoreView,
    encoder: &Encoder,
    queries: &[QueryTruth],
    options: &EvalOptions,
    reranker: Option<&Reranker>,
) -> anyhow::Result<Vec<QueryOutcome>> {
    let top_n = reranker.map_or(options.search.top_n, |r| r.candidates(options.search.top_n));
    let progress = Progress::new("eval", queries.len() as u64, Unit::Items("queries"), options.progress);
    let outcomes = queries
        .iter()
        .map(|q| {
            let excluded = q.excluded(snapshot);
            // Ask for enough answers that removing the excluded ones still leaves top_n.
            let params = SearchParams { top_n: top_n + excluded.len(), ..options.search };
            let exact_params = SearchParams { exact: true, prior: None, ..params };
            let keep = |hits| without_excluded(hits, |h: &search::Hit| h.panorama.id, &excluded, top_n);
            let mut timing = QueryTiming::default();
            let photo = match preprocess::open_image(&q.file, preprocess::DEFAULT_MAX_PIXELS) {
                Ok(photo) => photo,
                // One bad file must not void a long run: it is a miss, and reported.
                Err(err) => {
                    let reason = format!("{err:#}");
                    tracing::warn!(query = %q.file.display(), error = %reason, "query unreadable: counted as a miss");
                    let mut missed = outcome(snapshot, q, Vec::new(), &excluded, options.positive_dist_m, None, timing);
                    missed.unreadable = Some(reason);
                    return Ok(missed);
                }
            };
            let start = Instant::now();
            let (descriptor, local) = rerank::encode_query(encoder, &photo, reranker)?;
            timing.encode = start.elapsed().as_secs_f64() * 1e3;
            let exact = if options.ann_only && !options.search.exact {
                None
            } else {
                let start = Instant::now();
                let (exact, _) = search::search(snapshot, &descriptor, &exact_params)?;
                timing.exact_search = start.elapsed().as_secs_f64() * 1e3;
                Some(keep(exact))
            };
            let (ranked, ann_equals_exact) = match exact {
                Some(exact) if options.search.exact => (exact, None),
                exact => {
                    let (ann, t) = search::search(snapshot, &descriptor, &params)?;
                    (timing.ann, timing.rescore) = (t.ann, t.rescore);
                    let ann = keep(ann);
                    let ids = |h: &[search::Hit]| h.iter().take(10).map(|h| h.panorama.id).collect::<Vec<_>>();
                    let agree = exact.map(|exact| ids(&ann) == ids(&exact));
                    (ann, agree)
                }
            };
            let start = Instant::now();
            let ranked = match (reranker, &local) {
                (Some(reranker), Some(local)) => reranker.rerank(snapshot, ranked, local),
                _ => rerank::unranked(ranked),
            };
            timing.rerank = start.elapsed().as_secs_f64() * 1e3;
            Ok(outcome(snapshot, q, ranked, &excluded, options.positive_dist_m, ann_equals_exact, timing))
        })
        .inspect(|_| progress.inc(1))
        .collect();
    progress.finish();
    outcomes
}

fn outcome(
    snapshot: &dyn StoreView,
    q: &QueryTruth,
    hits: Vec<Reranked>,
    excluded: &HashSet<i64>,
    positive_dist_m: f64,
    ann_equals_exact: Option<bool>,
    timing_ms: QueryTiming,
) -> QueryOutcome {
    let positives = q.positives(snapshot, positive_dist_m);
    let own = q.own_panoramas(snapshot);
    let hits = rank_unique(hits, |r| r.hit.panorama.id, |r| r.rank_score);
    let answers: Vec<Answer> = hits
        .iter()
        .enumerate()
        .map(|(i, r)| (i, &r.hit, r))
        .map(|(i, h, r)| Answer {
            rank: i + 1,
            panorama_id: h.panorama.id,
            external_id: h.panorama.external_id.clone(),
            score: h.score,
            inliers: r.verification.map(|v| v.inliers),
            rank_score: r.rank_score,
            window: h.window,
            yaw_deg: h.yaw_deg,
            positive: positives.contains(&h.panorama.id),
            own: own.contains(&h.panorama.id),
            distance_m: q.position.zip(h.panorama.position).map(|(a, b)| geo::haversine_m(a, b)),
        })
        .collect();
    let found_at = first_hit(&answers.iter().map(|a| a.positive).collect::<Vec<_>>());
    let own_found_at = first_hit(&answers.iter().map(|a| a.own).collect::<Vec<_>>());
    // Yaw is only comparable within the query's own panorama.
    let yaw_error_deg = match (answers.first(), q.yaw_deg) {
        (Some(top), Some(truth)) if top.own => Some(yaw_error_deg(top.yaw_deg, truth)),
        _ => None,
    };
    let mut positives: Vec<i64> = positives.into_iter().collect();
    positives.sort_unstable();
    let mut excluded: Vec<i64> = excluded.iter().copied().collect();
    excluded.sort_unstable();
    QueryOutcome {
        file: q.file.clone(),
        position: q.position,
        true_yaw_deg: q.yaw_deg,
        positives,
        excluded,
        protocol: q.protocol.clone(),
        names_a_panorama: q.names_a_panorama(),
        answers,
        found_at,
        own_found_at,
        yaw_error_deg,
        ann_equals_exact,
        timing_ms,
        unreadable: None,
    }
}

/// Recall@N from the ranks of the first hit; None (never found) counts as a miss.
pub fn recall_from_ranks(ranks: &[Option<usize>], ns: &[usize]) -> Vec<f64> {
    ns.iter()
        .map(|&n| {
            let found = ranks.iter().filter(|r| r.is_some_and(|r| r <= n)).count();
            if ranks.is_empty() { 0.0 } else { found as f64 / ranks.len() as f64 }
        })
        .collect()
}

/// The figures of one evaluation run.
#[derive(Debug, Clone, Serialize)]
pub struct EvalSummary {
    pub queries: usize,
    /// Counted as misses (the standard protocol).
    pub queries_without_positives: usize,
    /// Place-level Recall@N, as fractions, at [`RECALL_AT`].
    pub recall: Vec<f64>,
    /// Queries that name their panorama; panorama-level recall is over these only.
    pub queries_naming_a_panorama: usize,
    pub own_panorama_recall: Option<Vec<f64>>,
    /// Place-level recall at N = 1, 2, ... up to the answers kept.
    pub recall_curve: Vec<f64>,
    pub yaw_errors_deg: Vec<f64>,
    pub mean_ms: QueryTiming,
    pub ann_top10_equals_exact: Option<f64>,
    /// The protocols named by the queries, in first-seen order (none for a file without the column).
    pub protocols: Vec<String>,
    /// Queries that exclude at least one gallery panorama.
    pub queries_with_exclusions: usize,
    /// Queries whose photo could not be read, counted as misses.
    pub unreadable_queries: usize,
}

pub fn summarize(outcomes: &[QueryOutcome]) -> EvalSummary {
    let n = outcomes.len().max(1) as f64;
    let ranks: Vec<Option<usize>> = outcomes.iter().map(|o| o.found_at).collect();
    let named: Vec<Option<usize>> = outcomes.iter().filter(|o| o.names_a_panorama).map(|o| o.own_found_at).collect();
    let depth = outcomes.iter().map(|o| o.answers.len()).max().unwrap_or(0);
    let agreements: Vec<bool> = outcomes.iter().filter_map(|o| o.ann_equals_exact).collect();
    let mean = |f: fn(&QueryTiming) -> f64| outcomes.iter().map(|o| f(&o.timing_ms)).sum::<f64>() / n;
    EvalSummary {
        queries: outcomes.len(),
        queries_without_positives: outcomes.iter().filter(|o| o.positives.is_empty()).count(),
        recall: recall_from_ranks(&ranks, &RECALL_AT),
        queries_naming_a_panorama: named.len(),
        own_panorama_recall: (!named.is_empty()).then(|| recall_from_ranks(&named, &RECALL_AT)),
        recall_curve: recall_from_ranks(&ranks, &(1..=depth).collect::<Vec<_>>()),
        yaw_errors_deg: outcomes.iter().filter_map(|o| o.yaw_error_deg).collect(),
        mean_ms: QueryTiming {
            encode: mean(|t| t.encode),
            exact_search: mean(|t| t.exact_search),
            ann: mean(|t| t.ann),
            rescore: mean(|t| t.rescore),
            rerank: mean(|t| t.rerank),
        },
        ann_top10_equals_exact: (!agreements.is_empty())
            .then(|| agreements.iter().filter(|&&a| a).count() as f64 / agreements.len() as f64),
        protocols: outcomes.iter().filter_map(|o| o.protocol.clone()).fold(Vec::new(), |mut seen, p| {
            if !seen.contains(&p) {
                seen.push(p);
            }
            seen
        }),
        queries_with_exclusions: outcomes.iter().filter(|o| !o.excluded.is_empty()).count(),
        unreadable_queries: outcomes.iter().filter(|o| o.unreadable.is_some()).count(),
    }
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

    fn record(id: i64, external_id: Option<&str>, position: Option<(f64, f64)>) -> PanoramaRecord {
        PanoramaRecord {
            id,
            external_id: external_id.map(str::to_owned),
            position,
            heading_deg: None,
            captured_at: None,
            width: 2048,
            height: 1024,
            coverage: None,
            image_sha256: String::new(),
            image_path: String::new(),
            created_at: String::new(),
            updated_at: String::new(),
            windows: crate::gallery::WindowSpan::Head { count: 16 },
        }
    }

    #[test]
    fn the_25_m_radius_decides_positives_by_distance() {
        // 0.0002° of latitude is about 22 m, 0.0003° about 33 m.
        let q = (48.0, 7.0);
        let gallery = [
            record(1, Some("pano_0002"), Some((48.0002, 7.0))),
            record(2, None, Some((48.0003, 7.0))),
            record(3, None, None),
            record(4, Some("pano_0008"), Some((49.0, 7.0))),
        ];
        let by_position = QueryTruth { position: Some(q), ..Default::default() };
        assert_eq!(by_position.positives_among(&gallery, DEFAULT_POSITIVE_DIST_M), HashSet::from([1]));
        assert_eq!(by_position.positives_among(&gallery, 40.0), HashSet::from([1, 2]), "the radius is a flag");
        let d = geo::haversine_m(q, (48.0002, 7.0));
        assert_eq!(by_position.positives_among(&gallery, d), HashSet::from([1]), "the radius is inclusive");
        // A name counts whatever the distance; without a position only names count.
        let named = QueryTruth { external_ids: vec!["pano_0008".into()], position: Some(q), ..Default::default() };
        assert_eq!(named.positives_among(&gallery, DEFAULT_POSITIVE_DIST_M), HashSet::from([1, 4]));
        assert_eq!(named.positives_among(&gallery, f64::NEG_INFINITY), HashSet::from([4]), "own panorama only");
        let by_id = QueryTruth { panorama_ids: vec![3, 99], ..Default::default() };
        assert_eq!(by_id.positives_among(&gallery, DEFAULT_POSITIVE_DIST_M), HashSet::from([3]), "99 is not live");
        let nothing = QueryTruth { position: Some((0.0, 0.0)), ..Default::default() };
        assert!(nothing.positives_among(&gallery, DEFAULT_POSITIVE_DIST_M).is_empty());
    }

    #[test]
    fn ties_are_broken_by_the_lower_id_whatever_the_input_order() {
        let positives = HashSet::from([3]);
        // 5 and 3 tie at 0.9: 3 ranks first, so the query is found at rank 1.
        let a = hit_flags(&[(5, 0.9), (3, 0.9), (7, 0.95)], &positives);
        let b = hit_flags(&[(3, 0.9), (7, 0.95), (5, 0.9)], &positives);
        assert_eq!(a, vec![false, true, false]);
        assert_eq!(a, b);
        assert_eq!(recall_at(&[a], &[1, 2]), vec![0.0, 1.0]);
        // The same tie with the positive holding the higher id loses it: R@2 misses.
        let c = hit_flags(&[(7, 0.95), (9, 0.9), (2, 0.9)], &HashSet::from([9]));
        assert_eq!(c, vec![false, false, true]);
    }

    #[test]
    fn a_duplicate_answer_is_ranked_once_and_cannot_push_a_positive_out() {
        // Panorama 4 listed twice (two windows): its best entry stays, the copy goes.
        let flags = hit_flags(&[(4, 0.9), (4, 0.8), (6, 0.7)], &HashSet::from([6]));
        assert_eq!(flags, vec![false, true]);
        assert_eq!(recall_at(&[flags], &[2]), vec![1.0]);
        let ranked = rank_unique(vec![(4, 0.8), (4, 0.9)], |s| s.0, |s| s.1);
        assert_eq!(ranked, vec![(4, 0.9)], "the best of the copies");
    }

    #[test]
    fn an_excluded_panorama_leaves_the_ranking_and_is_never_a_positive() {
        // The query was rendered from panorama 1 (external id "a"), which it excludes; panorama 2
        // stands 22 m away and is the positive it must be found by.
        let gallery = [
            record(1, Some("a"), Some((48.0, 7.0))),
            record(2, Some("b"), Some((48.0002, 7.0))),
            record(3, Some("c"), Some((49.0, 7.0))),
        ];
        let q = QueryTruth {
            position: Some((48.0, 7.0)),
            external_ids: vec!["a".into(), "b".into()],
            excluded_external_ids: vec!["a".into()],
            ..Default::default()
        };
        let excluded = q.excluded_among(&gallery);
        assert_eq!(excluded, HashSet::from([1]));
        let positives = q.positives_among(&gallery, DEFAULT_POSITIVE_DIST_M);
        assert_eq!(positives, HashSet::from([2]), "named and at distance 0, yet excluded");
        assert_eq!(q.positives_among(&gallery, f64::NEG_INFINITY), HashSet::from([2]), "nor an own panorama");
        let by_id = QueryTruth { panorama_ids: vec![1, 3], excluded_ids: vec![1], ..Default::default() };
        assert_eq!(by_id.excluded_among(&gallery), HashSet::from([1]));
        assert_eq!(by_id.positives_among(&gallery, DEFAULT_POSITIVE_DIST_M), HashSet::from([3]));

        // Search answers the excluded panorama first (the same pixels); it is dropped before
        // recall, so the neighbour is found at rank 1, not 2.
        let ranked = vec![(1, 0.99), (2, 0.8), (3, 0.7)];
        let kept = without_excluded(ranked.clone(), |s| s.0, &excluded, 20);
        assert_eq!(kept, vec![(2, 0.8), (3, 0.7)]);
        let flags = hit_flags(&kept, &positives);
        assert_eq!(first_hit(&flags), Some(1));
        assert_eq!(recall_at(&[flags], &[1]), vec![1.0]);
        // Search was asked for top_n + 1, so the cut still leaves top_n answers.
        assert_eq!(without_excluded(ranked.clone(), |s| s.0, &excluded, 1), vec![(2, 0.8)]);
        assert_eq!(without_excluded(ranked.clone(), |s| s.0, &HashSet::new(), 2), ranked[..2].to_vec());
    }

    #[test]
    fn positives_and_exclusions_are_read_by_id_or_external_id() {
        let dir = tempfile::tempdir().unwrap();
        let csv = dir.path().join("q.csv");
        std::fs::write(
            &csv,
            "file,lat,lon,positives,exclude,protocol\n\
             a.jpg,48,7,pano_0007;12,pano_0005,neighbour\n\
             b.jpg,48,7,3,,\n",
        )
        .unwrap();
        let q = read_queries(&csv).unwrap();
        assert_eq!(q[0].panorama_ids, vec![12]);
        assert_eq!(q[0].external_ids, vec!["pano_0007".to_owned()]);
        assert_eq!(q[0].excluded_external_ids, vec!["pano_0005".to_owned()]);
        assert!(q[0].excluded_ids.is_empty());
        assert_eq!(q[0].protocol.as_deref(), Some("neighbour"));
        assert_eq!((q[1].panorama_ids.clone(), q[1].protocol.clone()), (vec![3], None));
        assert!(q[1].excluded_external_ids.is_empty() && q[1].excluded_ids.is_empty());
    }

    #[test]
    fn query_positions_are_checked_as_the_manifest_checks_them() {
        let dir = tempfile::tempdir().unwrap();
        let csv = dir.path().join("q.csv");
        for (rows, error) in [
            ("file,lat,lon\na.jpg,48.5,\n", "q.csv line 2: lat and lon must be given together"),
            ("file,lat,lon\na.jpg,48.5,7\nb.jpg,95,7\n", "q.csv line 3: lat/lon (95, 7) out of range"),
            ("file,lat,lon,yaw_deg\na.jpg,48.5,7,NaN\n", "q.csv line 2: bad yaw_deg \"NaN\": not a number"),
            ("file,lat\na.jpg,48.5\n", "has only one of `lat` and `lon`"),
        ] {
            std::fs::write(&csv, rows).unwrap();
            let err = format!("{:#}", read_queries(&csv).unwrap_err());
            assert!(err.contains(error), "{rows:?}: {err}");
        }
    }

    #[test]
    fn recall_from_first_hit_ranks() {
        let ranks = [Some(1), Some(5), Some(6), None];
        assert_eq!(recall_from_ranks(&ranks, &[1, 5, 10, 20]), vec![0.25, 0.5, 0.75, 0.75]);
        assert_eq!(recall_from_ranks(&[], &[1]), vec![0.0]);
        assert_eq!(first_hit(&[false, false, true, true]), Some(3));
        assert_eq!(first_hit(&[false]), None);
    }

    fn outcome(found_at: Option<usize>, positives: Vec<i64>, names: bool, own_found_at: Option<usize>) -> QueryOutcome {
        QueryOutcome {
            file: PathBuf::new(),
            position: None,
            true_yaw_deg: None,
            positives,
            excluded: Vec::new(),
            protocol: None,
            names_a_panorama: names,
            answers: Vec::new(),
            found_at,
            own_found_at,
            yaw_error_deg: found_at.map(|_| 4.0),
            ann_equals_exact: Some(found_at.is_some()),
            timing_ms: QueryTiming { encode: 10.0, ..Default::default() },
            unreadable: None,
        }
    }

    #[test]
    fn the_summary_keeps_queries_without_positives_in_the_denominator() {
        let outcomes = [
            outcome(Some(1), vec![1], true, Some(1)),
            // Found at rank 2 by a neighbour within 25 m, while its own panorama is at rank 3.
            outcome(Some(2), vec![2, 3], true, Some(3)),
            // Only a position, no panorama within the radius: no positive at all.
            outcome(None, vec![], false, None),
            outcome(None, vec![4], true, None),
        ];
        let s = summarize(&outcomes);
        assert_eq!((s.queries, s.queries_without_positives, s.queries_naming_a_panorama), (4, 1, 3));
        assert_eq!(s.recall, vec![0.25, 0.5, 0.5, 0.5]);
        assert_eq!(s.own_panorama_recall, Some(vec![1.0 / 3.0, 2.0 / 3.0, 2.0 / 3.0, 2.0 / 3.0]));
        assert_eq!(s.yaw_errors_deg.len(), 2);
        assert_eq!(s.ann_top10_equals_exact, Some(0.5));
        assert_eq!(s.mean_ms.encode, 10.0);
        assert!(s.protocols.is_empty() && s.queries_with_exclusions == 0);
        let named = |protocol: &str| QueryOutcome {
            protocol: Some(protocol.into()),
            excluded: vec![1],
            ..outcome(None, vec![], false, None)
        };
        let s = summarize(&[named("hard"), named("neighbour"), named("hard")]);
        assert_eq!((s.protocols, s.queries_with_exclusions), (vec!["hard".to_owned(), "neighbour".to_owned()], 3));
    }
}
