//! A query set of one [`Protocol`] over input panoramas (`panoloc make-queries`): the photos as
//! JPEGs and `queries.csv`, with the ground truth and what was drawn for each photo.
//!
//! Every parameter is drawn up front from one generator, in input order, so the set depends only
//! on the seed and the inputs, whatever the threads do. The columns by protocol:
//! - `synthetic`: `file,external_id,lat,lon,yaw_deg,pitch_deg,roll_deg,hfov_deg,width,height`, exactly
//!   as before the other protocols existed (the bytes are pinned).
//! - `hard`: the same, then `protocol`, the photometric draws, the white balance, `occlusion` (the
//!   drawn share), `occluded_fraction` (the share actually covered) and `occluders`
//!   (`SOURCE:left,top,w,h>x,y,w,h` joined by `;`: the region cut from panorama SOURCE, by external
//!   id or file name, and where it was pasted).
//! - `neighbour`: `file,lat,lon,positives,exclude,protocol,source_yaw_deg,...`: the source
//!   panorama A is in `exclude`, the other panoramas within 25 m in `positives` (by external id),
//!   and the view's yaw is `source_yaw_deg`, not `yaw_deg`, because it is a yaw in A, which is
//!   not comparable with the yaw of a neighbour `eval` finds.

use std::collections::HashMap;
use std::collections::hash_map::Entry;
use std::fs;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use image::RgbImage;
use rayon::prelude::*;

use super::DEFAULT_POSITIVE_DIST_M;
use super::queries::{HardParams, Protocol, QueryParams, render_hard, render_query};
use crate::encoder::preprocess;
use crate::geo;
use crate::indexer::sources::SourcePanorama;
use crate::progress::{Progress, Unit};
use crate::rng::Rng;

#[derive(Debug, Clone, Copy)]
pub struct QuerySetOptions {
    pub protocol: Protocol,
    pub seed: u64,
    /// Queries per panorama (per eligible panorama for `neighbour`).
    pub per_panorama: usize,
    /// `neighbour`: how close another panorama must be to count as a positive (inclusive).
    pub neighbour_radius_m: f64,
}

impl Default for QuerySetOptions {
    fn default() -> Self {
        Self { protocol: Protocol::Synthetic, seed: 0, per_panorama: 2, neighbour_radius_m: DEFAULT_POSITIVE_DIST_M }
    }
}

/// What `neighbour` could use: only a panorama with GPS, an external id (to exclude it by) and at
/// least one other panorama within the radius yields queries.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct NeighbourCounts {
    pub eligible: usize,
    pub without_gps: usize,
    pub without_neighbour: usize,
    pub without_external_id: usize,
}

#[derive(Debug, Clone)]
pub struct QuerySetSummary {
    pub queries: usize,
    pub csv: PathBuf,
    /// Set for the `neighbour` protocol.
    pub neighbour: Option<NeighbourCounts>,
}

/// For each position, the indices of the others within `radius_m` (inclusive), in order; none for
/// a panorama without GPS, and never the panorama itself.
pub fn neighbours_within(positions: &[Option<(f64, f64)>], radius_m: f64) -> Vec<Vec<usize>> {
    positions
        .iter()
        .enumerate()
        .map(|(i, a)| {
            let Some(a) = a else { return Vec::new() };
            positions
                .iter()
                .enumerate()
                .filter(|&(j, b)| j != i && b.is_some_and(|b| geo::haversine_m(*a, b) <= radius_m))
                .map(|(j, _)| j)
                .collect()
        })
        .collect()
}

/// Renders the query set of `options.protocol` from `sources` into `out` (created if needed).
pub fn write_query_set(
    sources: &[SourcePanorama],
    options: &QuerySetOptions,
    out: &Path,
) -> anyhow::Result<QuerySetSummary> {
    write_query_set_shown(sources, options, out, false)
}

/// [`write_query_set`], with its progress on stderr when `progress` is set (`make-queries`).
pub fn write_query_set_shown(
    sources: &[SourcePanorama],
    options: &QuerySetOptions,
    out: &Path,
    progress: bool,
) -> anyhow::Result<QuerySetSummary> {
    if sources.is_empty() {
        bail!("no panoramas found");
    }
    fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut rng = Rng::new(options.seed);
    let per = options.per_panorama;
    let mut neighbour = None;
    let (header, rows) = match options.protocol {
        Protocol::Synthetic => {
            warn_unmatched(sources);
            // The draw order of the protocol's first version: panorama by panorama, query by query.
            let groups = draw_groups(0..sources.len(), per, |_| QueryParams::draw(&mut rng));
            let rows = render_groups(sources, &groups, progress, |pano, i, name, q| {
                let source = &sources[i];
                fs::write(out.join(name), render_query(pano, q)?)?;
                let mut row = vec![name.to_owned(), source.meta.external_id.clone().unwrap_or_default()];
                row.extend(position_cells(source));
                row.extend(view_cells(q));
                Ok(row)
            })?;
            (SYNTHETIC_HEADER.to_vec(), rows)
        }
        Protocol::Hard => {
            warn_unmatched(sources);
            let groups = draw_groups(0..sources.len(), per, |i| HardParams::draw(&mut rng, i, sources.len()));
            let rows = render_groups(sources, &groups, progress, |pano, i, name, h| {
                let source = &sources[i];
                // Decoded per query: a cache of other panoramas would hold hundreds of MB.
                let mut others: HashMap<usize, RgbImage> = HashMap::new();
                for o in &h.occluders {
                    if let Entry::Vacant(e) = others.entry(o.source) {
                        e.insert(open(&sources[o.source])?);
                    }
                }
                let images: Vec<&RgbImage> = h.occluders.iter().map(|o| &others[&o.source]).collect();
                fs::write(out.join(name), render_hard(pano, h, &images)?)?;
                let mut row = vec![name.to_owned(), source.meta.external_id.clone().unwrap_or_default()];
                row.extend(position_cells(source));
                row.extend(view_cells(&h.view));
                row.push(Protocol::Hard.name().to_owned());
                row.extend(photometric_cells(&h.view, Some(h.white_balance)));
                row.push(format!("{:.4}", h.occlusion));
                row.push(format!("{:.4}", h.occluded_fraction()));
                let occluders: Vec<String> = h
                    .occluders
                    .iter()
                    .zip(&images)
                    .map(|(o, img)| {
                        let (l, t, w, hh) = o.source_box(img.width(), img.height());
                        format!(
                            "{}:{l},{t},{w},{hh}>{},{},{},{}",
                            name_of(&sources[o.source]),
                            o.x,
                            o.y,
                            o.width,
                            o.height
                        )
                    })
                    .collect();
                row.push(occluders.join(";"));
                Ok(row)
            })?;
            (HARD_HEADER.to_vec(), rows)
        }
        Protocol::Neighbour => {
            let positions: Vec<_> = sources.iter().map(|s| s.meta.position).collect();
            let near = neighbours_within(&positions, options.neighbour_radius_m);
            let mut counts = NeighbourCounts::default();
            let mut eligible = Vec::new();
            for (i, s) in sources.iter().enumerate() {
                if s.meta.position.is_none() {
                    counts.without_gps += 1;
                } else if near[i].is_empty() {
                    counts.without_neighbour += 1;
                } else if s.meta.external_id.is_none() {
                    counts.without_external_id += 1;
                } else {
                    counts.eligible += 1;
                    eligible.push(i);
                }
            }
            // Fail before rendering anything on a name `eval` would misread.
            for &i in &eligible {
                for &j in std::iter::once(&i).chain(&near[i]) {
                    if let Some(e) = &sources[j].meta.external_id {
                        check_listable(e)?;
                    }
                }
            }
            neighbour = Some(counts);
            let groups = draw_groups(eligible.iter().copied(), per, |_| QueryParams::draw(&mut rng));
            let rows = render_groups(sources, &groups, progress, |pano, i, name, q| {
                let source = &sources[i];
                fs::write(out.join(name), render_query(pano, q)?)?;
                let positives: Vec<&str> =
                    near[i].iter().filter_map(|&j| sources[j].meta.external_id.as_deref()).collect();
                let mut row = vec![name.to_owned()];
                row.extend(position_cells(source));
                row.push(positives.join(";"));
                row.push(source.meta.external_id.clone().expect("eligible panoramas have one"));
                row.push(Protocol::Neighbour.name().to_owned());
                row.extend(view_cells(q));
                row.extend(photometric_cells(q, None));
                Ok(row)
            })?;
            (NEIGHBOUR_HEADER.to_vec(), rows)
        }
    };
    let path = out.join("queries.csv");
    let mut csv = csv::Writer::from_path(&path)?;
    csv.write_record(&header)?;
    for row in &rows {
        csv.write_record(row)?;
    }
    csv.flush()?;
    Ok(QuerySetSummary { queries: rows.len(), csv: path, neighbour })
}

const SYNTHETIC_HEADER: [&str; 10] =
    ["file", "external_id", "lat", "lon", "yaw_deg", "pitch_deg", "roll_deg", "hfov_deg", "width", "height"];

const HARD_HEADER: [&str; 26] = [
    "file",
    "external_id",
    "lat",
    "lon",
    "yaw_deg",
    "pitch_deg",
    "roll_deg",
    "hfov_deg",
    "width",
    "height",
    "protocol",
    "brightness",
    "contrast",
    "saturation",
    "hue",
    "gamma",
    "blur_sigma",
    "noise_sigma",
    "jpeg_quality",
    "noise_seed",
    "wb_r",
    "wb_g",
    "wb_b",
    "occlusion",
    "occluded_fraction",
    "occluders",
];

const NEIGHBOUR_HEADER: [&str; 21] = [
    "file",
    "lat",
    "lon",
    "positives",
    "exclude",
    "protocol",
    "source_yaw_deg",
    "pitch_deg",
    "roll_deg",
    "hfov_deg",
    "width",
    "height",
    "brightness",
    "contrast",
    "saturation",
    "hue",
    "gamma",
    "blur_sigma",
    "noise_sigma",
    "jpeg_quality",
    "noise_seed",
];

/// `eval` reads an integer in `positives` or `exclude` as a gallery id and anything else as an
/// external id, so an external id that parses as an integer (or holds the `;` separator) cannot be
/// listed there unambiguously.
fn check_listable(external_id: &str) -> anyhow::Result<()> {
    if external_id.trim().parse::<i64>().is_ok() || external_id.contains(';') || external_id.trim().is_empty() {
        bail!(
            "external id {external_id:?} cannot be listed in `positives`/`exclude` (an integer there is a gallery \
             id, `;` separates entries)"
        );
    }
    Ok(())
}

fn warn_unmatched(sources: &[SourcePanorama]) {
    let unmatched = sources.iter().filter(|s| s.meta.external_id.is_none() && s.meta.position.is_none()).count();
    if unmatched > 0 {
        tracing::warn!(unmatched, "panoramas without external_id or GPS: their queries will have no ground truth");
    }
}

/// Draws `per` parameter sets for each panorama index in turn (the order fixes the set).
fn draw_groups<P>(
    panoramas: impl Iterator<Item = usize>,
    per: usize,
    mut draw: impl FnMut(usize) -> P,
) -> Vec<(usize, Vec<P>)> {
    panoramas.map(|i| (i, (0..per).map(|_| draw(i)).collect::<Vec<_>>())).filter(|(_, q)| !q.is_empty()).collect()
}

/// Opens each group's panorama once, in parallel, and renders its queries (`q{i:05}_{k}.jpg`) in
/// order; the rows come back in input order.
fn render_groups<P: Sync>(
    sources: &[SourcePanorama],
    groups: &[(usize, Vec<P>)],
    progress: bool,
    render: impl Fn(&RgbImage, usize, &str, &P) -> anyhow::Result<Vec<String>> + Sync,
) -> anyhow::Result<Vec<Vec<String>>> {
    let total = groups.iter().map(|(_, p)| p.len() as u64).sum();
    let shown = Progress::new("rendering queries", total, Unit::Items("queries"), progress);
    let rows = groups
        .par_iter()
        .map(|(i, params)| -> anyhow::Result<Vec<Vec<String>>> {
            let source = &sources[*i];
            let pano = open(source)?;
            let one = |(k, p)| {
                let row = render(&pano, *i, &format!("q{i:05}_{k}.jpg"), p);
                shown.inc(1);
                row
            };
            params.iter().enumerate().map(one).collect()
        })
        .collect::<anyhow::Result<Vec<_>>>()?
        .concat();
    shown.finish();
    Ok(rows)
}

fn open(source: &SourcePanorama) -> anyhow::Result<RgbImage> {
    preprocess::open_image(&source.path, preprocess::DEFAULT_MAX_PIXELS)
}

/// How an occluder names the panorama it was cut from.
fn name_of(source: &SourcePanorama) -> String {
    source
        .meta
        .external_id
        .clone()
        .unwrap_or_else(|| source.path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default())
}

fn position_cells(source: &SourcePanorama) -> [String; 2] {
    let (lat, lon) = source.meta.position.map(|(a, b)| (a.to_string(), b.to_string())).unzip();
    [lat.unwrap_or_default(), lon.unwrap_or_default()]
}

fn view_cells(q: &QueryParams) -> [String; 6] {
    [
        format!("{:.3}", q.yaw_deg),
        format!("{:.3}", q.pitch_deg),
        format!("{:.3}", q.roll_deg),
        format!("{:.3}", q.hfov_deg),
        q.width.to_string(),
        q.height.to_string(),
    ]
}

fn photometric_cells(q: &QueryParams, white_balance: Option<[f64; 3]>) -> Vec<String> {
    let mut cells = vec![
        format!("{:.4}", q.brightness),
        format!("{:.4}", q.contrast),
        format!("{:.4}", q.saturation),
        format!("{:.4}", q.hue),
        format!("{:.4}", q.gamma),
        format!("{:.4}", q.blur_sigma),
        format!("{:.4}", q.noise_sigma),
        q.jpeg_quality.to_string(),
        q.noise_seed.to_string(),
    ];
    cells.extend(white_balance.into_iter().flatten().map(|g| format!("{g:.4}")));
    cells
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gallery::PanoramaMeta;

    /// 0.0002° of latitude is about 22 m, 0.0003° about 33 m.
    const A: (f64, f64) = (48.0, 7.0);
    const B: (f64, f64) = (48.0002, 7.0);
    const C: (f64, f64) = (48.0005, 7.0);

    #[test]
    fn neighbours_are_the_others_within_the_radius() {
        let positions = [Some(A), Some(B), Some(C), None, Some((49.0, 7.0)), Some(A)];
        let near = neighbours_within(&positions, 25.0);
        // B is 22 m from A and 33 m from C (55 m from A); the last panorama stands where A does.
        assert_eq!(near, vec![vec![1, 5], vec![0, 5], vec![], vec![], vec![], vec![0, 1]]);
        let d = geo::haversine_m(A, B);
        assert_eq!(neighbours_within(&positions[..2], d), vec![vec![1], vec![0]], "the radius is inclusive");
        assert_eq!(neighbours_within(&positions[..2], d - 1e-6), vec![Vec::<usize>::new(), vec![]]);
    }

    /// A test panorama's position and external id.
    type Meta<'a> = (Option<(f64, f64)>, Option<&'a str>);

    /// Small distinct panoramas in `dir`, with these positions and external ids.
    fn sources(dir: &Path, metas: &[Meta]) -> Vec<SourcePanorama> {
        metas
            .iter()
            .enumerate()
            .map(|(i, (position, external_id))| {
                let path = dir.join(format!("p{i}.png"));
                let pano = RgbImage::from_fn(256, 128, |x, y| {
                    image::Rgb([(x * (i as u32 + 1)) as u8, (y * 2) as u8, (40 * i as u32 + (x ^ y)) as u8])
                });
                pano.save(&path).unwrap();
                let meta = PanoramaMeta {
                    position: *position,
                    external_id: external_id.map(str::to_owned),
                    ..Default::default()
                };
                SourcePanorama { path, meta }
            })
            .collect()
    }

    fn rows(csv: &Path) -> Vec<HashMap<String, String>> {
        let mut reader = csv::Reader::from_path(csv).unwrap();
        let headers = reader.headers().unwrap().clone();
        reader
            .records()
            .map(|r| headers.iter().zip(r.unwrap().iter()).map(|(h, v)| (h.to_owned(), v.to_owned())).collect())
            .collect()
    }

    fn files(dir: &Path) -> Vec<(String, Vec<u8>)> {
        let mut out: Vec<_> = fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .map(|p| (p.file_name().unwrap().to_string_lossy().into_owned(), fs::read(&p).unwrap()))
            .collect();
        out.sort();
        out
    }

    #[test]
    fn neighbour_queries_exclude_their_source_and_name_the_others_within_25_m() {
        let dir = tempfile::tempdir().unwrap();
        let srcs = sources(
            dir.path(),
            &[
                (Some(A), Some("a")),
                (Some(B), Some("b")),
                (Some(C), Some("c")),  // 33 m from B: no neighbour
                (None, Some("nogps")), // no GPS
                (Some(B), None),       // a neighbour of a and b, but cannot be excluded
                (Some((49.0, 7.0)), Some("far")),
            ],
        );
        let options = QuerySetOptions { protocol: Protocol::Neighbour, seed: 5, per_panorama: 2, ..Default::default() };
        let out = dir.path().join("q");
        let summary = write_query_set(&srcs, &options, &out).unwrap();
        let counts = summary.neighbour.unwrap();
        assert_eq!(
            counts,
            NeighbourCounts { eligible: 2, without_gps: 1, without_neighbour: 2, without_external_id: 1 }
        );
        let table = rows(&summary.csv);
        assert_eq!((summary.queries, table.len()), (4, 4), "2 per eligible panorama");
        let by_source: Vec<(&str, &str, &str)> =
            table.iter().map(|r| (r["exclude"].as_str(), r["positives"].as_str(), r["file"].as_str())).collect();
        // The unnamed panorama at B still counts for eval, by the query's lat/lon.
        assert_eq!(
            by_source,
            vec![
                ("a", "b", "q00000_0.jpg"),
                ("a", "b", "q00000_1.jpg"),
                ("b", "a", "q00001_0.jpg"),
                ("b", "a", "q00001_1.jpg")
            ]
        );
        for r in &table {
            assert_eq!(r["protocol"], "neighbour");
            assert!(!r.contains_key("yaw_deg"), "a yaw in the excluded panorama is not comparable");
            assert!(out.join(&r["file"]).is_file());
        }
        assert_eq!((table[0]["lat"].as_str(), table[2]["lat"].as_str()), ("48", "48.0002"));

        // `eval` reads the set back: the source is excluded and never a positive.
        let truth = crate::eval::read_queries(&summary.csv).unwrap();
        assert_eq!(truth[0].excluded_external_ids, vec!["a".to_owned()]);
        assert_eq!(truth[0].external_ids, vec!["b".to_owned()]);
        assert_eq!(truth[0].protocol.as_deref(), Some("neighbour"));

        // A numeric external id would read back as a gallery id: refused.
        let numeric = sources(dir.path(), &[(Some(A), Some("12")), (Some(B), Some("b"))]);
        assert!(write_query_set(&numeric, &options, &dir.path().join("n")).is_err());
    }

    #[test]
    fn the_same_seed_gives_the_same_files_in_every_protocol() {
        let dir = tempfile::tempdir().unwrap();
        let srcs = sources(dir.path(), &[(Some(A), Some("a")), (Some(B), Some("b")), (None, Some("c"))]);
        for protocol in Protocol::ALL {
            let make = |seed: u64, name: &str| {
                let options = QuerySetOptions { protocol, seed, per_panorama: 1, ..Default::default() };
                let out = dir.path().join(format!("{protocol}_{name}"));
                write_query_set(&srcs, &options, &out).unwrap();
                files(&out)
            };
            let (first, again, other) = (make(3, "a"), make(3, "b"), make(4, "c"));
            assert!(first.len() >= 3, "{protocol}: photos and queries.csv");
            assert_eq!(first, again, "{protocol}: same seed, same bytes");
            assert_ne!(first, other, "{protocol}: another seed, other photos");
        }
    }

    #[test]
    fn hard_queries_record_every_draw_and_their_occluders() {
        let dir = tempfile::tempdir().unwrap();
        let srcs = sources(dir.path(), &[(None, Some("a")), (None, Some("b")), (None, Some("c"))]);
        let options = QuerySetOptions { protocol: Protocol::Hard, seed: 9, per_panorama: 2, ..Default::default() };
        let summary = write_query_set(&srcs, &options, &dir.path().join("q")).unwrap();
        let table = rows(&summary.csv);
        assert_eq!(table.len(), 6);
        for r in &table {
            assert_eq!(r["protocol"], "hard");
            for column in HARD_HEADER {
                assert!(r.contains_key(column), "{column}");
            }
            let covered: f64 = r["occluded_fraction"].parse().unwrap();
            assert!((0.0..=0.30).contains(&covered) && covered <= r["occlusion"].parse::<f64>().unwrap() + 1e-4);
            let occluders: Vec<&str> = r["occluders"].split(';').filter(|o| !o.is_empty()).collect();
            assert!((1..=3).contains(&occluders.len()), "{occluders:?}");
            for o in occluders {
                let source = o.split(':').next().unwrap();
                assert!(["a", "b", "c"].contains(&source) && source != r["external_id"], "{o}");
            }
        }
    }
}
