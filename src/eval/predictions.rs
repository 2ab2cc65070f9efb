//! `eval --predictions FILE`: every query's ranked answers, for analysis outside panoloc.
//!
//! The format follows the extension:
//! - `.csv`: one row per (query, rank): `query,rank,panorama_id,external_id,score,window_index,
//!   window_yaw_deg,yaw_deg,positive,own,distance_m,found_at`; a query without answers gets one
//!   row with rank 0.
//! - `.jsonl` (or `.json`): one object per query, in input order: `{"file", "position",
//!   "true_yaw_deg", "positives", "excluded", "found_at", "own_found_at", "yaw_error_deg",
//!   "answers": [...]}`, each answer with `rank`, `panorama_id`, `external_id`, `score`, `window` (index, yaw, FoV,
//!   pixel box), `yaw_deg`, `positive`, `own`, `distance_m`.

use std::io::Write;
use std::path::Path;

use anyhow::bail;

use super::QueryOutcome;
use crate::durable;

pub fn write_predictions(path: &Path, outcomes: &[QueryOutcome]) -> anyhow::Result<()> {
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or_default().to_ascii_lowercase();
    let bytes = match ext.as_str() {
        "csv" => to_csv(outcomes)?,
        "jsonl" | "json" => to_jsonl(outcomes)?,
        _ => bail!("--predictions {}: the name must end in .csv or .jsonl", path.display()),
    };
    durable::write_atomic(path, |f| Ok(f.write_all(&bytes)?))
}

fn to_jsonl(outcomes: &[QueryOutcome]) -> anyhow::Result<Vec<u8>> {
    let mut out = Vec::new();
    for o in outcomes {
        serde_json::to_writer(
            &mut out,
            &serde_json::json!({
                "file": o.file,
                "position": o.position,
                "true_yaw_deg": o.true_yaw_deg,
                "positives": o.positives,
                "excluded": o.excluded,
                "found_at": o.found_at,
                "own_found_at": o.own_found_at,
                "yaw_error_deg": o.yaw_error_deg,
                "unreadable": o.unreadable,
                "answers": o.answers,
            }),
        )?;
        out.write_all(b"\n")?;
    }
    Ok(out)
}

fn to_csv(outcomes: &[QueryOutcome]) -> anyhow::Result<Vec<u8>> {
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record([
        "query",
        "rank",
        "panorama_id",
        "external_id",
        "score",
        "window_index",
        "window_yaw_deg",
        "yaw_deg",
        "positive",
        "own",
        "distance_m",
        "found_at",
    ])?;
    let opt = |v: Option<String>| v.unwrap_or_default();
    for o in outcomes {
        let file = o.file.display().to_string();
        let found = opt(o.found_at.map(|r| r.to_string()));
        if o.answers.is_empty() {
            w.write_record([file.as_str(), "0", "", "", "", "", "", "", "", "", "", found.as_str()])?;
        }
        for a in &o.answers {
            w.write_record([
                file.clone(),
                a.rank.to_string(),
                a.panorama_id.to_string(),
                opt(a.external_id.clone()),
                format!("{:.6}", a.score),
                a.window.index.to_string(),
                format!("{:.3}", a.window.yaw_deg),
                format!("{:.3}", a.yaw_deg),
                a.positive.to_string(),
                a.own.to_string(),
                opt(a.distance_m.map(|d| format!("{d:.1}"))),
                found.clone(),
            ])?;
        }
    }
    w.into_inner().map_err(|e| anyhow::anyhow!("{e}"))
}
