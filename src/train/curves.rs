//! The training log: one CSV row per epoch (appended, so a resumed run continues it) and the
//! curves drawn from it into a self-contained SVG.

use std::path::Path;

use anyhow::Context;
use serde::{Deserialize, Serialize};

/// What one epoch measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochRecord {
    pub epoch: usize,
    /// Mean loss per trained query over the epoch's batches (before each batch's step).
    pub loss: f64,
    /// (query, negative) pairs that violated the margin, summed over the epoch.
    pub active_triplets: usize,
    /// Queries the epoch's mining gave a triplet.
    pub triplets: usize,
    /// Validation Recall@1 and @5 in percent, after the epoch.
    pub val_r1: f64,
    pub val_r5: f64,
    pub seconds: f64,
}

/// Appends one row to the log at `path`, writing the header first when the file is new.
pub fn append(path: &Path, record: &EpochRecord) -> anyhow::Result<()> {
    let new = !path.exists();
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("opening {}", path.display()))?;
    let mut writer = csv::WriterBuilder::new().has_headers(new).from_writer(file);
    writer.serialize(record)?;
    writer.flush()?;
    Ok(())
}

/// Reads the log back (empty when there is none yet).
pub fn read(path: &Path) -> anyhow::Result<Vec<EpochRecord>> {
    if !path.exists() {
        return Ok(Vec::new());
    }
    let mut reader = csv::Reader::from_path(path).with_context(|| format!("opening {}", path.display()))?;
    reader.deserialize().map(|r| r.with_context(|| format!("reading {}", path.display()))).collect()
}

/// Two charts side by side: the loss, and validation R@1 and R@5, by epoch.
pub fn svg(records: &[EpochRecord]) -> String {
    let (w, h) = (420.0, 260.0);
    let loss: Vec<(f64, f64)> = records.iter().map(|r| (r.epoch as f64, r.loss)).collect();
    let r1: Vec<(f64, f64)> = records.iter().map(|r| (r.epoch as f64, r.val_r1)).collect();
    let r5: Vec<(f64, f64)> = records.iter().map(|r| (r.epoch as f64, r.val_r5)).collect();
    let max_loss = loss.iter().map(|p| p.1).fold(1e-9, f64::max);
    let lo_recall = r1.iter().chain(&r5).map(|p| p.1).fold(100.0, f64::min).floor();
    let mut out = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"11\">",
        2.0 * w
    );
    out += &chart(0.0, w, h, "training loss", &[("loss", "#c0392b", &loss)], (0.0, max_loss));
    out += &chart(
        w,
        w,
        h,
        "validation recall (%)",
        &[("R@1", "#2471a3", &r1), ("R@5", "#27ae60", &r5)],
        (lo_recall.min(99.0), 100.0),
    );
    out + "</svg>\n"
}

/// A named, coloured line of (epoch, value) points.
type Series<'a> = (&'a str, &'a str, &'a [(f64, f64)]);

/// One chart at x offset `left`: axes, the y range's ends, epoch ticks and a polyline per series.
fn chart(left: f64, w: f64, h: f64, title: &str, series: &[Series], (y0, y1): (f64, f64)) -> String {
    let (pl, pr, pt, pb) = (48.0, 12.0, 24.0, 32.0);
    let last = series.iter().flat_map(|s| s.2.iter().map(|p| p.0)).fold(1.0, f64::max);
    let first = series.iter().flat_map(|s| s.2.iter().map(|p| p.0)).fold(last, f64::min);
    let span = (last - first).max(1.0);
    let x = |e: f64| left + pl + (e - first) / span * (w - pl - pr);
    let y = |v: f64| pt + (1.0 - (v - y0) / (y1 - y0).max(1e-9)) * (h - pt - pb);
    let mut out = format!(
        "<text x=\"{}\" y=\"14\">{title}</text><line x1=\"{}\" y1=\"{}\" x2=\"{}\" y2=\"{}\" stroke=\"#444\"/>\
         <line x1=\"{}\" y1=\"{pt}\" x2=\"{}\" y2=\"{}\" stroke=\"#444\"/>",
        left + pl,
        left + pl,
        h - pb,
        left + w - pr,
        h - pb,
        left + pl,
        left + pl,
        h - pb
    );
    out += &format!(
        "<text x=\"{}\" y=\"{}\" text-anchor=\"end\">{y1:.3}</text><text x=\"{}\" y=\"{}\" text-anchor=\"end\">{y0:.3}</text>",
        left + pl - 4.0,
        pt + 4.0,
        left + pl - 4.0,
        h - pb
    );
    out += &format!(
        "<text x=\"{}\" y=\"{}\">epoch {first:.0}</text><text x=\"{}\" y=\"{}\" text-anchor=\"end\">epoch {last:.0}</text>",
        left + pl,
        h - 12.0,
        left + w - pr,
        h - 12.0
    );
    for (k, (name, colour, points)) in series.iter().enumerate() {
        let path: Vec<String> = points.iter().map(|&(e, v)| format!("{:.1},{:.1}", x(e), y(v))).collect();
        out += &format!(
            "<polyline fill=\"none\" stroke=\"{colour}\" stroke-width=\"2\" points=\"{}\"/>\
             <text x=\"{}\" y=\"{}\" fill=\"{colour}\">{name}</text>",
            path.join(" "),
            left + w - pr - 40.0,
            pt + 14.0 * (k as f64 + 1.0)
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_log_round_trips_and_is_drawn() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("log.csv");
        let row = |epoch| EpochRecord {
            epoch,
            loss: 0.5 / epoch as f64,
            active_triplets: 100 - epoch,
            triplets: 40,
            val_r1: 50.0 + epoch as f64,
            val_r5: 70.0,
            seconds: 1.5,
        };
        append(&path, &row(1)).unwrap();
        append(&path, &row(2)).unwrap();
        let records = read(&path).unwrap();
        assert_eq!(records, vec![row(1), row(2)]);
        let svg = svg(&records);
        assert!(svg.starts_with("<svg") && svg.matches("<polyline").count() == 3, "{svg}");
    }
}
