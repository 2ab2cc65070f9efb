//! `eval --report report.html`: one self-contained HTML page in the spirit of PanoVPR's Fig. 6.
//!
//! For a sample of queries it shows the photo and its top-3 panoramas with the matched window
//! outlined (in two parts when the window wraps the seam), right or wrong, with scores. A
//! Recall@N curve and a yaw-error histogram are inline SVG. Images are inline base64 JPEG, so
//! the file opens offline and fetches nothing.

use std::collections::HashMap;
use std::collections::hash_map::Entry;
use std::fmt::Write as _;
use std::io::{Cursor, Write as _};
use std::path::{Path, PathBuf};

use image::RgbImage;
use image::codecs::jpeg::JpegEncoder;

use super::{EvalSummary, QueryOutcome, RECALL_AT};
use crate::durable;
use crate::encoder::preprocess;
use crate::gallery::{PanoramaRecord, StoreView};
use crate::imageops::{self, ResizeFilter};

const PANO_THUMB_WIDTH: u32 = 360;
const QUERY_THUMB_HEIGHT: u32 = 180;
const TOP: usize = 3;
/// Yaw errors are binned by this many degrees up to `YAW_HIST_MAX`, then one overflow bin.
const YAW_BIN_DEG: f64 = 2.5;
const YAW_HIST_MAX: f64 = 30.0;

pub struct ReportOptions {
    /// How many queries to show.
    pub sample: usize,
    /// Lines describing the run (gallery, encoder, windows), shown at the top.
    pub context: Vec<(String, String)>,
}

/// Writes the report. `image_path` finds a panorama's stored image.
pub fn write_report(
    path: &Path,
    outcomes: &[QueryOutcome],
    summary: &EvalSummary,
    snapshot: &dyn StoreView,
    image_path: &dyn Fn(&PanoramaRecord) -> PathBuf,
    options: &ReportOptions,
) -> anyhow::Result<()> {
    let html = render(outcomes, summary, snapshot, image_path, options)?;
    durable::write_atomic(path, |f| Ok(f.write_all(html.as_bytes())?))
}

/// The report as a string.
pub fn render(
    outcomes: &[QueryOutcome],
    summary: &EvalSummary,
    snapshot: &dyn StoreView,
    image_path: &dyn Fn(&PanoramaRecord) -> PathBuf,
    options: &ReportOptions,
) -> anyhow::Result<String> {
    let mut h = String::new();
    h.push_str(
        "<!doctype html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>panoloc evaluation</title>\n<style>\
         body{font:14px sans-serif;margin:1.5em;color:#222}table{border-collapse:collapse}\
         td,th{border:1px solid #ccc;padding:2px 8px;text-align:left}.row{display:flex;gap:10px;\
         align-items:flex-start;margin:0 0 18px;overflow-x:auto}figure{margin:0}figcaption{font-size:12px;max-width:360px}\
         .ok{color:#080}.bad{color:#c00}.charts{display:flex;gap:30px;flex-wrap:wrap}</style></head><body>\n\
         <h1>panoloc evaluation</h1>\n<table>",
    );
    for (k, v) in &options.context {
        let _ = write!(h, "<tr><th>{}</th><td>{}</td></tr>", esc(k), esc(v));
    }
    let _ = write!(
        h,
        "<tr><th>queries</th><td>{} ({} without any positive, counted as misses)</td></tr>",
        summary.queries, summary.queries_without_positives
    );
    for (n, r) in RECALL_AT.iter().zip(&summary.recall) {
        let _ = write!(h, "<tr><th>R@{n}</th><td>{:.2} %</td></tr>", 100.0 * r);
    }
    h.push_str("</table>\n<div class=\"charts\">\n");
    h.push_str(&recall_curve_svg(&summary.recall_curve));
    h.push_str(&yaw_histogram_svg(&summary.yaw_errors_deg));
    h.push_str("</div>\n");

    let picked = sample(outcomes, options.sample);
    let _ = write!(
        h,
        "<h2>{} sample queries</h2>\n<p>Misses at rank 1 first, then queries spread over the set. Each row: the \
         query, then its top {TOP} panoramas; the outline is the best window (green: a positive, red: not).</p>\n",
        picked.len()
    );
    let mut thumbs: HashMap<i64, (String, f64)> = HashMap::new();
    for &i in &picked {
        let o = &outcomes[i];
        let photo = preprocess::open_image(&o.file, preprocess::DEFAULT_MAX_PIXELS)?;
        let qw = (f64::from(photo.width()) * f64::from(QUERY_THUMB_HEIGHT) / f64::from(photo.height().max(1))) as u32;
        let status = match o.found_at {
            Some(1) => "<span class=\"ok\">found at rank 1</span>".to_owned(),
            Some(r) => format!("<span class=\"bad\">found at rank {r}</span>"),
            None => "<span class=\"bad\">not found</span>".to_owned(),
        };
        let truth = o.true_yaw_deg.map(|y| format!(", true yaw {y:.1}°")).unwrap_or_default();
        let _ = write!(
            h,
            "<div class=\"row\"><figure><img alt=\"query\" src=\"data:image/jpeg;base64,{}\" height=\"{}\">\
             <figcaption>{}<br>{status}{truth}</figcaption></figure>",
            jpeg_base64(&imageops::resize(&photo, qw.max(1), QUERY_THUMB_HEIGHT, ResizeFilter::Bilinear, None)?)?,
            QUERY_THUMB_HEIGHT,
            esc(&o.file.file_name().unwrap_or_default().to_string_lossy()),
        );
        for a in o.answers.iter().take(TOP) {
            let Some(record) = snapshot.panorama(a.panorama_id) else { continue };
            let (data, scale) = &*match thumbs.entry(a.panorama_id) {
                Entry::Occupied(e) => e.into_mut(),
                Entry::Vacant(e) => {
                    let pano = preprocess::open_image(&image_path(record), preprocess::DEFAULT_MAX_PIXELS)?;
                    let small =
                        imageops::resize(&pano, PANO_THUMB_WIDTH, PANO_THUMB_WIDTH / 2, ResizeFilter::Bilinear, None)?;
                    e.insert((jpeg_base64(&small)?, f64::from(PANO_THUMB_WIDTH) / f64::from(record.width)))
                }
            };
            let colour = if a.positive { "#0a0" } else { "#d00" };
            let (w, th) = (PANO_THUMB_WIDTH, PANO_THUMB_WIDTH / 2);
            let _ = write!(
                h,
                "<figure><svg width=\"{w}\" height=\"{th}\" viewBox=\"0 0 {w} {th}\">\
                 <image width=\"{w}\" height=\"{th}\" href=\"data:image/jpeg;base64,{data}\"/>"
            );
            for part in a.window.bbox.split_at_seam(record.width) {
                let _ = write!(
                    h,
                    "<rect x=\"{:.1}\" y=\"{:.1}\" width=\"{:.1}\" height=\"{:.1}\" fill=\"none\" stroke=\"{colour}\" \
                     stroke-width=\"3\"/>",
                    f64::from(part.x) * scale,
                    f64::from(part.y) * scale,
                    f64::from(part.width) * scale,
                    f64::from(part.height) * scale
                );
            }
            let verdict =
                if a.positive { "<span class=\"ok\">right</span>" } else { "<span class=\"bad\">wrong</span>" };
            let name = a.external_id.clone().unwrap_or_else(|| format!("#{}", a.panorama_id));
            let dist = a.distance_m.map(|d| format!(", {d:.0} m away")).unwrap_or_default();
            let _ = write!(
                h,
                "</svg><figcaption>{}. {} ({verdict}), score {:.3}, window {} at yaw {:.1}°, estimate {:.1}°{dist}\
                 </figcaption></figure>",
                a.rank,
                esc(&name),
                a.score,
                a.window.index,
                a.window.yaw_deg,
                a.yaw_deg
            );
        }
        h.push_str("</div>\n");
    }
    h.push_str("</body></html>\n");
    Ok(h)
}

/// Up to `k` queries: misses at rank 1 first (at most half), then the rest evenly spread.
pub fn sample(outcomes: &[QueryOutcome], k: usize) -> Vec<usize> {
    let (misses, hits): (Vec<usize>, Vec<usize>) = (0..outcomes.len()).partition(|&i| outcomes[i].found_at != Some(1));
    let hits_taken = hits.len().min(k - misses.len().min(k.div_ceil(2)));
    // Too few hits leaves room for more misses.
    let mut picked: Vec<usize> = misses.iter().copied().take(k - hits_taken).collect();
    picked.extend((0..hits_taken).map(|j| hits[j * hits.len() / hits_taken]));
    picked
}

/// Recall (%) against N = 1, 2, ...: a polyline with the reported Ns marked.
fn recall_curve_svg(curve: &[f64]) -> String {
    let (w, ht, left, bottom, top, right) = (460.0, 280.0, 45.0, 35.0, 35.0, 15.0);
    let (pw, ph) = (w - left - right, ht - top - bottom);
    let n = curve.len().max(2) as f64;
    let x = |k: f64| left + (k - 1.0) / (n - 1.0) * pw;
    let y = |r: f64| top + (1.0 - r) * ph;
    let mut s = format!(
        "<svg width=\"{w}\" height=\"{ht}\" role=\"img\"><title>Recall@N</title>\
         <text x=\"{left}\" y=\"14\" font-size=\"12\">Recall@N (%)</text>"
    );
    for tick in [0.0, 0.25, 0.5, 0.75, 1.0] {
        let _ = write!(
            s,
            "<line x1=\"{left}\" x2=\"{}\" y1=\"{y:.1}\" y2=\"{y:.1}\" stroke=\"#ddd\"/>\
             <text x=\"{}\" y=\"{:.1}\" font-size=\"11\" text-anchor=\"end\">{:.0}</text>",
            left + pw,
            left - 4.0,
            y(tick) + 4.0,
            100.0 * tick,
            y = y(tick)
        );
    }
    for k in (1..=curve.len()).filter(|k| *k == 1 || k % 5 == 0) {
        let _ = write!(
            s,
            "<text x=\"{:.1}\" y=\"{}\" font-size=\"11\" text-anchor=\"middle\">{k}</text>",
            x(k as f64),
            ht - bottom + 15.0
        );
    }
    let _ = write!(
        s,
        "<text x=\"{:.1}\" y=\"{}\" font-size=\"11\" text-anchor=\"middle\">N</text>",
        left + pw / 2.0,
        ht - 4.0
    );
    let points: Vec<String> =
        curve.iter().enumerate().map(|(i, r)| format!("{:.1},{:.1}", x(i as f64 + 1.0), y(*r))).collect();
    let _ =
        write!(s, "<polyline fill=\"none\" stroke=\"#1565c0\" stroke-width=\"2\" points=\"{}\"/>", points.join(" "));
    for &k in RECALL_AT.iter().filter(|&&k| k <= curve.len()) {
        let r = curve[k - 1];
        let _ = write!(
            s,
            "<circle cx=\"{:.1}\" cy=\"{:.1}\" r=\"3\" fill=\"#1565c0\"/>\
             <text x=\"{:.1}\" y=\"{:.1}\" font-size=\"10\" text-anchor=\"middle\">{:.1}</text>",
            x(k as f64),
            y(r),
            x(k as f64),
            y(r) + 14.0,
            100.0 * r
        );
    }
    s.push_str("</svg>\n");
    s
}

/// Counts of |yaw error| per bin, the last bin holding everything from `YAW_HIST_MAX` up.
pub fn yaw_histogram(errors: &[f64]) -> Vec<usize> {
    let bins = (YAW_HIST_MAX / YAW_BIN_DEG) as usize;
    let mut counts = vec![0; bins + 1];
    for e in errors {
        counts[((e / YAW_BIN_DEG).floor().max(0.0) as usize).min(bins)] += 1;
    }
    counts
}

fn yaw_histogram_svg(errors: &[f64]) -> String {
    let counts = yaw_histogram(errors);
    let (w, ht, left, bottom, top) = (460.0, 280.0, 45.0, 35.0, 35.0);
    let (pw, ph) = (w - left - 15.0, ht - top - bottom);
    let max = counts.iter().copied().max().unwrap_or(0).max(1) as f64;
    let bar = pw / counts.len() as f64;
    let mut s = format!(
        "<svg width=\"{w}\" height=\"{ht}\" role=\"img\"><title>yaw error</title>\
         <text x=\"{left}\" y=\"14\" font-size=\"12\">|yaw error| of correct top-1 hits ({} queries), degrees</text>",
        errors.len()
    );
    for (i, &c) in counts.iter().enumerate() {
        let bh = c as f64 / max * ph;
        let _ = write!(
            s,
            "<rect x=\"{:.1}\" y=\"{:.1}\" width=\"{:.1}\" height=\"{bh:.1}\" fill=\"#ef6c00\"><title>{c}</title></rect>",
            left + i as f64 * bar + 1.0,
            top + ph - bh,
            bar - 2.0
        );
        if c > 0 {
            let _ = write!(
                s,
                "<text x=\"{:.1}\" y=\"{:.1}\" font-size=\"10\" text-anchor=\"middle\">{c}</text>",
                left + (i as f64 + 0.5) * bar,
                top + ph - bh - 3.0
            );
        }
        if i % 2 == 0 || i == counts.len() - 1 {
            let label = if i == counts.len() - 1 {
                format!("≥{YAW_HIST_MAX:.0}")
            } else {
                format!("{:.0}", i as f64 * YAW_BIN_DEG)
            };
            let _ = write!(
                s,
                "<text x=\"{:.1}\" y=\"{}\" font-size=\"11\" text-anchor=\"middle\">{label}</text>",
                left + i as f64 * bar + if i == counts.len() - 1 { bar / 2.0 } else { 0.0 },
                ht - bottom + 15.0
            );
        }
    }
    s.push_str("</svg>\n");
    s
}

fn jpeg_base64(image: &RgbImage) -> anyhow::Result<String> {
    let mut bytes = Vec::new();
    JpegEncoder::new_with_quality(&mut Cursor::new(&mut bytes), 80).encode_image(image)?;
    Ok(base64(&bytes))
}

/// Standard base64 with padding (RFC 4648), for `data:` URIs.
pub fn base64(bytes: &[u8]) -> String {
    const ALPHABET: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for chunk in bytes.chunks(3) {
        let b = [chunk[0], *chunk.get(1).unwrap_or(&0), *chunk.get(2).unwrap_or(&0)];
        let n = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
        for (i, shift) in [18, 12, 6, 0].into_iter().enumerate() {
            out.push(if i <= chunk.len() { ALPHABET[(n >> shift) as usize & 63] as char } else { '=' });
        }
    }
    out
}

fn esc(text: &str) -> String {
    text.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_matches_rfc_4648_vectors() {
        for (plain, coded) in
            [("", ""), ("f", "Zg=="), ("fo", "Zm8="), ("foo", "Zm9v"), ("foob", "Zm9vYg=="), ("foobar", "Zm9vYmFy")]
        {
            assert_eq!(base64(plain.as_bytes()), coded);
        }
    }

    #[test]
    fn yaw_errors_fall_in_their_bins_with_an_overflow_bin() {
        let counts = yaw_histogram(&[0.0, 2.4, 2.5, 29.9, 30.0, 179.0]);
        assert_eq!(counts.len(), 13);
        assert_eq!((counts[0], counts[1], counts[11], counts[12]), (2, 1, 1, 2));
    }

    fn outcome(found_at: Option<usize>) -> QueryOutcome {
        QueryOutcome {
            file: PathBuf::new(),
            position: None,
            true_yaw_deg: None,
            positives: vec![],
            excluded: vec![],
            protocol: None,
            names_a_panorama: true,
            answers: vec![],
            found_at,
            own_found_at: found_at,
            yaw_error_deg: None,
            ann_equals_exact: None,
            timing_ms: Default::default(),
            unreadable: None,
        }
    }

    #[test]
    fn the_sample_shows_misses_first_then_spread_hits() {
        let outcomes: Vec<QueryOutcome> =
            (0..20).map(|i| outcome(if i == 3 || i == 7 { None } else { Some(1) })).collect();
        let picked = sample(&outcomes, 6);
        assert_eq!(&picked[..2], &[3, 7]);
        assert_eq!(picked.len(), 6);
        assert!(picked[2..].iter().all(|&i| outcomes[i].found_at == Some(1)));
        let mut unique = picked.clone();
        unique.sort_unstable();
        unique.dedup();
        assert_eq!(unique.len(), 6, "no query twice");
        assert_eq!(sample(&outcomes, 50).len(), 20, "never more than there are");
    }
}
