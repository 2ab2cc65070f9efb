//! Who may be a positive or a negative for a training query (by geography), and the mining that
//! picks, with the current model, each query's best positive and hardest negatives.

use crate::eval::QueryTruth;
use crate::geo;

/// What labelling needs to know of a training panorama.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PanoramaPlace {
    pub external_id: Option<String>,
    pub position: Option<(f64, f64)>,
}

/// The panoramas (indices into the training panoramas, ascending) a query may be trained against.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct QueryLabels {
    /// Named by the query, or within the positive distance of it; never an excluded one.
    pub positives: Vec<usize>,
    /// Neither named nor excluded, and farther than the negative distance (or of unknown distance:
    /// a panorama without GPS is its own place, as `eval`'s ground truth treats it).
    pub negatives: Vec<usize>,
}

/// Labels one query. A panorama between the two distances is neither: too near to be a safe
/// negative, too far to be a sure positive.
pub fn label(
    truth: &QueryTruth,
    panoramas: &[PanoramaPlace],
    positive_dist_m: f64,
    negative_dist_m: f64,
) -> QueryLabels {
    let mut labels = QueryLabels::default();
    for (i, p) in panoramas.iter().enumerate() {
        let names = |list: &[String]| p.external_id.as_ref().is_some_and(|e| list.contains(e));
        if names(&truth.excluded_external_ids) {
            continue;
        }
        let distance = match (truth.position, p.position) {
            (Some(a), Some(b)) => Some(geo::haversine_m(a, b)),
            _ => None,
        };
        if names(&truth.external_ids) || distance.is_some_and(|d| d <= positive_dist_m) {
            labels.positives.push(i);
        } else if distance.is_none_or(|d| d > negative_dist_m) {
            labels.negatives.push(i);
        }
    }
    labels
}

/// One training example: a query, its best positive and its hardest negatives (panorama indices).
#[derive(Debug, Clone, PartialEq)]
pub struct Triplet {
    pub query: usize,
    pub positive: usize,
    pub negatives: Vec<usize>,
    /// The nearest window of the positive, then of each negative, when they were mined.
    pub windows: Vec<u32>,
}

/// Mines triplets from the distances of a cache refresh: `distances[i * panoramas.len() + j]` is
/// d(query `queries[i]`, panorama `panoramas[j]`) under the current model, over a sample of both,
/// and `nearest` (laid out alike) the window that distance is to. Each query gets its nearest
/// positive in the sample and its `negatives` nearest negatives in the sample; a query whose
/// sample holds no positive or too few negatives yields nothing.
pub fn mine(
    distances: &[f32],
    nearest: &[u32],
    queries: &[usize],
    panoramas: &[usize],
    labels: &[QueryLabels],
    negatives: usize,
) -> Vec<Triplet> {
    assert_eq!(distances.len(), nearest.len(), "a nearest window for every distance");
    let mut triplets = Vec::new();
    let rows = distances.chunks_exact(panoramas.len()).zip(nearest.chunks_exact(panoramas.len()));
    for ((row, windows), &query) in rows.zip(queries) {
        let label = &labels[query];
        // (distance, panorama, its nearest window) for the sampled panoramas of `set`.
        let scored = |set: &[usize]| -> Vec<(f32, usize, u32)> {
            (0..panoramas.len())
                .filter(|&j| set.binary_search(&panoramas[j]).is_ok())
                .map(|j| (row[j], panoramas[j], windows[j]))
                .collect()
        };
        let Some(&(_, positive, positive_window)) = scored(&label.positives).iter().min_by(|a, b| a.0.total_cmp(&b.0))
        else {
            continue;
        };
        let mut hard = scored(&label.negatives);
        if hard.len() < negatives {
            continue;
        }
        hard.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let hard = &hard[..negatives];
        triplets.push(Triplet {
            query,
            positive,
            negatives: hard.iter().map(|h| h.1).collect(),
            windows: std::iter::once(positive_window).chain(hard.iter().map(|h| h.2)).collect(),
        });
    }
    triplets
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Panoramas along a street, 4 m apart (1 m ≈ 9e-6° of latitude), and one without GPS.
    fn street() -> Vec<PanoramaPlace> {
        let mut places: Vec<PanoramaPlace> = (0..8)
            .map(|i| PanoramaPlace {
                external_id: Some(format!("p{i}")),
                position: Some((48.0 + f64::from(i) * 4.0 * 9e-6, 7.0)),
            })
            .collect();
        places.push(PanoramaPlace { external_id: Some("nogps".into()), position: None });
        places
    }

    #[test]
    fn labels_follow_the_two_distances_and_the_exclusions() {
        let places = street();
        let truth = QueryTruth {
            external_ids: vec!["p1".into()],
            position: places[1].position,
            excluded_external_ids: vec!["p2".into()],
            ..Default::default()
        };
        let labels = label(&truth, &places, 10.0, 25.0);
        // p0 (4 m) and p1 (named) are positives, p2 is excluded, p3 (8 m) is a positive,
        // p4-p7 (12-24 m) are neither; the panorama without GPS is a negative.
        assert_eq!(labels.positives, vec![0, 1, 3]);
        assert_eq!(labels.negatives, vec![8]);
        let far = label(&truth, &places, 10.0, 15.0);
        assert_eq!(far.negatives, vec![5, 6, 7, 8], "16, 20 and 24 m are past 15 m");
    }

    #[test]
    fn mining_picks_the_nearest_positive_and_the_hardest_negatives() {
        let labels = vec![
            QueryLabels { positives: vec![0, 1], negatives: vec![2, 3, 4, 5] },
            QueryLabels { positives: vec![5], negatives: vec![0, 1, 2] },
            QueryLabels { positives: vec![3], negatives: vec![0, 1, 2, 4, 5] },
        ];
        // Sampled panoramas 5, 0, 1, 2, 4 (3 left out) for queries 0, 1 and 2.
        let panoramas = [5, 0, 1, 2, 4];
        #[rustfmt::skip]
        let distances = [
            0.9, 0.8, 0.4, 0.7, 1.2,   // query 0: positive 1 (0.4) beats 0 (0.8); negatives 2 (0.7), 5 (0.9)
            0.3, 0.6, 0.5, 0.2, 0.1,   // query 1: positive 5; negatives 2 (0.2), 1 (0.5); 4 is not one
            0.1, 0.2, 0.3, 0.4, 0.5,   // query 2: its only positive, 3, is not in the sample
        ];
        // The nearest window of each pair: its column number, plus 10 per query row.
        let nearest: Vec<u32> = (0..15).map(|i| i / 5 * 10 + i % 5).collect();
        let triplets = mine(&distances, &nearest, &[0, 1, 2], &panoramas, &labels, 2);
        assert_eq!(
            triplets,
            vec![
                Triplet { query: 0, positive: 1, negatives: vec![2, 5], windows: vec![2, 3, 0] },
                Triplet { query: 1, positive: 5, negatives: vec![2, 1], windows: vec![10, 13, 12] },
            ]
        );
        let none = mine(&distances, &nearest, &[0, 1, 2], &panoramas, &labels, 4);
        assert_eq!(none, vec![], "too few negatives in the sample");
    }
}
