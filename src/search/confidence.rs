//! Confidence: the probability that a returned panorama is a true match (within the positive
//! radius of the photo's place), from its score and its margin over the best candidate at another
//! place (`search::Hit::margin`). With re-ranking, the score is the rank score and the margin is
//! over the re-ranked order; such a fit names its ranking in its key (see [`key`]).
//!
//! The model is Platt scaling, a logistic regression `p = σ(a + b·score + c·margin)`, fitted by
//! `panoloc calibrate` on held-out queries (never the evaluation split). Cosine scores alone are
//! poorly calibrated: a street whose panoramas all look alike gives high scores to every result, so
//! the margin carries most of the signal. A gallery stores its own fit in its catalog; the
//! built-in fit covers the default encoder and window plan.

use anyhow::{Context, ensure};
use serde::{Deserialize, Serialize};

use crate::gallery::{GalleryConfig, Store};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    pub intercept: f64,
    pub score_weight: f64,
    pub margin_weight: f64,
    /// Which descriptor space and window plan it was fitted for (`encoder id` + window plan JSON).
    pub fitted_for: String,
    /// Where the fit came from, for people.
    pub source: String,
    pub samples: usize,
}

/// One returned result with whether it was right.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    pub score: f64,
    pub margin: f64,
    pub correct: bool,
}

/// Built-in fits (fitted for, intercept, score weight, margin weight, samples); see [`builtin`].
/// All were fitted with the margin over another place (`Hit::margin`, or over the re-ranked order)
/// on synthetic and hard queries. The keys spell the plan's JSON on purpose, as a pin: a fit holds
/// only for the plan it was fitted on, so a change to `WindowConfig::product_default` must fail
/// `the_builtin_fit_covers_the_default_configuration` and be refitted, not inherit this fit.
const BUILTIN: &[(&str, f64, f64, f64, usize)] = &[
    (
        // The default encoder and window plan (four banks), re-ranked as `--rerank` does by default.
        "dinov2-s14.b7v/vlad32-03e5c0b4/224x224+crop/bilinear \
         {\"kind\":{\"kind\":\"gnomonic\",\"fov_deg\":60.0},\"extra_banks\":[{\"kind\":\"gnomonic\",\"fov_deg\":60.0,\
         \"pitch_deg\":20.0},{\"kind\":\"gnomonic\",\"fov_deg\":45.0},{\"kind\":\"gnomonic\",\"fov_deg\":90.0}],\
         \"count\":16,\"cyclic\":true,\"width\":224,\"height\":224} rerank k=20 w=1.5",
        -13.340042824763744,
        18.297023772650363,
        22.638247770808793,
        4458,
    ),
    (
        // The default encoder and window plan (four banks), in the search's own order (`--rerank 0`).
        "dinov2-s14.b7v/vlad32-03e5c0b4/224x224+crop/bilinear \
         {\"kind\":{\"kind\":\"gnomonic\",\"fov_deg\":60.0},\"extra_banks\":[{\"kind\":\"gnomonic\",\"fov_deg\":60.0,\
         \"pitch_deg\":20.0},{\"kind\":\"gnomonic\",\"fov_deg\":45.0},{\"kind\":\"gnomonic\",\"fov_deg\":90.0}],\
         \"count\":16,\"cyclic\":true,\"width\":224,\"height\":224}",
        -13.173338665325911,
        21.44473548915014,
        61.54188276954283,
        4458,
    ),
    (
        // The default encoder with one bank of 60° windows (the default plan before banks).
        "dinov2-s14.b7v/vlad32-03e5c0b4/224x224+crop/bilinear \
         {\"kind\":{\"kind\":\"gnomonic\",\"fov_deg\":60.0},\"count\":16,\"cyclic\":true,\"width\":224,\"height\":224}",
        -13.039984904834586,
        21.619330422141797,
        49.40077370739986,
        4500,
    ),
    (
        // One bank of 60° windows, re-ranked as `--rerank` does by default.
        "dinov2-s14.b7v/vlad32-03e5c0b4/224x224+crop/bilinear \
         {\"kind\":{\"kind\":\"gnomonic\",\"fov_deg\":60.0},\"count\":16,\"cyclic\":true,\"width\":224,\"height\":224} \
         rerank k=20 w=1.5",
        -14.705311366179792,
        21.405760445211403,
        31.717804849227058,
        4500,
    ),
    (
        // The default before issue 13 (`--model mobilenetv2`), so its galleries keep a confidence.
        "mobilenetv2/mean/224x224+crop/bilinear \
         {\"kind\":{\"kind\":\"gnomonic\",\"fov_deg\":60.0},\"count\":16,\"cyclic\":true,\"width\":224,\"height\":224}",
        -15.046886906433183,
        16.592187575074693,
        54.54347793990102,
        4500,
    ),
];

/// The built-in fit for a configuration, if there is one. Each was made by `scripts/calibrate.sh`
/// on the odd (training) split of ../shared/data, never the evaluation split; docs/RESULTS.md
/// gives the command and its reliability on the evaluation split.
pub fn builtin(fitted_for: &str) -> Option<Calibration> {
    BUILTIN.iter().find(|b| b.0 == fitted_for).map(|&(key, intercept, score_weight, margin_weight, samples)| {
        Calibration {
            intercept,
            score_weight,
            margin_weight,
            fitted_for: key.to_string(),
            source: "built-in: scripts/calibrate.sh on the training split of ../shared/data".to_string(),
            samples,
        }
    })
}

/// What a calibration must have been fitted for to apply to a gallery built with `config` and
/// searched with `ranking` (how the answer is ordered beyond the search's cosine, e.g. a re-ranker's
/// parameters; None for the search's own order): its encoder id, window plan and ranking. Scores
/// and margins of another ranking are another scale.
pub fn key(config: &GalleryConfig, ranking: Option<&str>) -> String {
    let base = format!("{} {}", config.encoder, serde_json::to_string(&config.windows).unwrap_or_default());
    match ranking {
        Some(ranking) => format!("{base} {ranking}"),
        None => base,
    }
}

/// The gallery's own calibration, else the built-in one when it fits the gallery and `ranking`.
/// The gallery keeps its calibration as data; one fitted for another configuration does not apply.
pub async fn for_gallery(gallery: &impl Store, ranking: Option<&str>) -> anyhow::Result<Option<Calibration>> {
    let key = key(&gallery.config(), ranking);
    if let Some(json) = gallery.stored_calibration().await? {
        let own: Calibration = serde_json::from_str(&json).context("reading the stored calibration")?;
        if own.fitted_for == key {
            return Ok(Some(own));
        }
    }
    Ok(builtin(&key))
}

/// Stores a calibration fitted on held-out queries against the gallery's configuration.
pub async fn store(gallery: &impl Store, calibration: &Calibration) -> anyhow::Result<()> {
    let base = key(&gallery.config(), None);
    ensure!(
        calibration.fitted_for == base || calibration.fitted_for.starts_with(&format!("{base} ")),
        "the calibration was fitted for another configuration"
    );
    gallery.set_stored_calibration(&serde_json::to_string(calibration)?).await
}

impl Calibration {
    pub fn probability(&self, score: f64, margin: f64) -> f64 {
        sigmoid(self.intercept + self.score_weight * score + self.margin_weight * margin)
    }

    /// Fits the logistic model by Newton's method with a small ridge (so separable data stays finite).
    pub fn fit(samples: &[Sample], fitted_for: String, source: String) -> anyhow::Result<Self> {
        anyhow::ensure!(samples.len() >= 10, "need at least 10 samples to calibrate, got {}", samples.len());
        let positives = samples.iter().filter(|s| s.correct).count();
        anyhow::ensure!(
            positives > 0 && positives < samples.len(),
            "calibration needs both right and wrong results ({positives} of {} right)",
            samples.len()
        );
        let ridge = 1e-3;
        let mut w = [0.0f64; 3];
        for _ in 0..100 {
            let mut grad = [0.0f64; 3];
            let mut hess = [[0.0f64; 3]; 3];
            for s in samples {
                let x = [1.0, s.score, s.margin];
                let p = sigmoid(w[0] + w[1] * x[1] + w[2] * x[2]);
                let y = if s.correct { 1.0 } else { 0.0 };
                for i in 0..3 {
                    grad[i] += (p - y) * x[i];
                    for j in 0..3 {
                        hess[i][j] += p * (1.0 - p) * x[i] * x[j];
                    }
                }
            }
            for i in 1..3 {
                grad[i] += ridge * w[i];
                hess[i][i] += ridge;
            }
            hess[0][0] += 1e-9;
            let step = solve3(hess, grad).ok_or_else(|| anyhow::anyhow!("calibration did not converge"))?;
            for i in 0..3 {
                w[i] -= step[i];
            }
            if step.iter().map(|v| v.abs()).fold(0.0, f64::max) < 1e-10 {
                break;
            }
        }
        anyhow::ensure!(w.iter().all(|v| v.is_finite()), "calibration diverged");
        Ok(Self {
            intercept: w[0],
            score_weight: w[1],
            margin_weight: w[2],
            fitted_for,
            source,
            samples: samples.len(),
        })
    }
}

/// Expected calibration error over `bins` equal-width bins, and the Brier score.
pub fn reliability(predictions: &[(f64, bool)], bins: usize) -> (f64, f64) {
    if predictions.is_empty() {
        return (0.0, 0.0);
    }
    let mut sums = vec![(0.0f64, 0.0f64, 0usize); bins.max(1)];
    let mut brier = 0.0;
    for &(p, y) in predictions {
        let y = if y { 1.0 } else { 0.0 };
        let bin = ((p * bins as f64) as usize).min(bins - 1);
        sums[bin].0 += p;
        sums[bin].1 += y;
        sums[bin].2 += 1;
        brier += (p - y) * (p - y);
    }
    let n = predictions.len() as f64;
    let ece = sums.iter().filter(|b| b.2 > 0).map(|b| (b.0 - b.1).abs() / n).sum();
    (ece, brier / n)
}

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// Solves a 3x3 system by Cramer's rule; None when singular.
fn solve3(a: [[f64; 3]; 3], b: [f64; 3]) -> Option<[f64; 3]> {
    let det = |m: [[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let d = det(a);
    if d.abs() < 1e-300 {
        return None;
    }
    let mut x = [0.0; 3];
    for (k, xk) in x.iter_mut().enumerate() {
        let mut m = a;
        for i in 0..3 {
            m[i][k] = b[i];
        }
        *xk = det(m) / d;
    }
    Some(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fit_recovers_a_known_logistic_model() {
        // Labels drawn from p = σ(-8 + 10·score + 20·margin) with a fixed LCG.
        let truth = |s: f64, m: f64| sigmoid(-8.0 + 10.0 * s + 20.0 * m);
        let mut state = 12345u64;
        let mut next = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let samples: Vec<Sample> = (0..20000)
            .map(|_| {
                let (score, margin) = (0.4 + 0.6 * next(), -0.2 + 0.4 * next());
                Sample { score, margin, correct: next() < truth(score, margin) }
            })
            .collect();
        let c = Calibration::fit(&samples, String::new(), String::new()).unwrap();
        assert!((c.intercept + 8.0).abs() < 1.0, "{c:?}");
        assert!((c.score_weight - 10.0).abs() < 1.5, "{c:?}");
        assert!((c.margin_weight - 20.0).abs() < 2.0, "{c:?}");
        let predictions: Vec<(f64, bool)> =
            samples.iter().map(|s| (c.probability(s.score, s.margin), s.correct)).collect();
        let (ece, _) = reliability(&predictions, 10);
        assert!(ece < 0.02, "ece {ece}");
    }

    #[test]
    fn the_builtin_fit_covers_the_default_configuration() {
        let encoder = crate::encoder::EncoderConfig::product_default();
        let windows = crate::windows::WindowConfig::product_default(224, 224);
        let key = format!("{} {}", encoder.id(), serde_json::to_string(&windows).unwrap());
        let fit = builtin(&key).expect("a built-in fit for the default configuration");
        // A clear best match is confident; a middling score tied with another place is not; a
        // margin over another place raises the confidence of the same score.
        assert!(fit.probability(0.9, 0.1) > 0.9);
        assert!(fit.probability(0.5, 0.0) < 0.5);
        assert!(fit.probability(0.6, 0.1) > fit.probability(0.6, 0.0));
    }

    #[test]
    fn refuses_one_sided_data() {
        let s = vec![Sample { score: 0.9, margin: 0.1, correct: true }; 20];
        assert!(Calibration::fit(&s, String::new(), String::new()).is_err());
    }
}
