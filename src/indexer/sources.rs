//! Where panoramas come from and what is known about them before decoding.
//!
//! An input is one of:
//! - a folder with `manifest.csv`, or a `.csv` file named directly (columns `file`, `lat`, `lon`,
//!   `heading_deg`, `captured_at`, `external_id`, and `h_coverage_deg` + `v_coverage_deg` for an
//!   image that is not a full 360° x 180° panorama; only `file` is required; `file` is relative to
//!   the CSV's folder unless absolute);
//! - a Pitts250k-P2E split folder (or its `database_pano_clean`), whose file names carry UTM
//!   coordinates: `@easting@northing@zone@band@...@.jpg`;
//! - panorama files, or a folder of them, described by their EXIF GPS and XMP GPano heading.

use std::fs;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};

use crate::csv_table::{CsvRow, CsvTable};
use crate::gallery::PanoramaMeta;
use crate::geo::{self, UtmZone};
use crate::windows::Coverage;

/// A panorama to index, with the metadata found beside or inside it.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SourcePanorama {
    pub path: PathBuf,
    pub meta: PanoramaMeta,
}

/// The Pitts250k-P2E gallery folder.
pub const PITTS_DATABASE: &str = "database_pano_clean";
pub const MANIFEST: &str = "manifest.csv";

/// What [`scan`] found: the panoramas, and the manifest rows it had to skip.
#[derive(Debug, Default)]
pub struct Scan {
    pub panoramas: Vec<SourcePanorama>,
    pub rejected: Vec<RejectedRow>,
}

/// A manifest row that was skipped, with where it is and why.
#[derive(Debug, Clone, PartialEq)]
pub struct RejectedRow {
    pub manifest: PathBuf,
    /// 1-based, as an editor shows it (the header is line 1).
    pub line: u64,
    pub error: String,
}

impl std::fmt::Display for RejectedRow {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} line {}: {}", self.manifest.display(), self.line, self.error)
    }
}

/// Expands every input into panoramas, in a stable order (inputs in order, files by name), and
/// fails on the first bad manifest row. For tools that need every row; `index` uses [`scan`].
pub fn discover(inputs: &[PathBuf], utm_zone: Option<UtmZone>) -> anyhow::Result<Vec<SourcePanorama>> {
    let scan = scan(inputs, utm_zone)?;
    if let Some(row) = scan.rejected.first() {
        bail!("{row}");
    }
    Ok(scan.panoramas)
}

/// Expands every input into panoramas like [`discover`], but a bad manifest row is skipped and
/// returned in [`Scan::rejected`], so one typo does not stop a run over thousands of rows. A
/// manifest whose header is wrong (an unknown column, no `file`) is an error: every row would be.
pub fn scan(inputs: &[PathBuf], utm_zone: Option<UtmZone>) -> anyhow::Result<Scan> {
    fn add_manifest(path: &Path, out: &mut Scan) -> anyhow::Result<()> {
        let manifest = read_manifest_rows(path)?;
        out.panoramas.extend(manifest.panoramas);
        out.rejected.extend(manifest.rejected);
        Ok(())
    }
    let mut out = Scan::default();
    for input in inputs {
        if input.is_file() && input.extension().is_some_and(|e| e.eq_ignore_ascii_case("csv")) {
            add_manifest(input, &mut out)?;
        } else if input.is_file() {
            out.panoramas.push(from_image_metadata(input)?);
        } else if input.join(MANIFEST).is_file() {
            add_manifest(&input.join(MANIFEST), &mut out)?;
        } else if input.join(PITTS_DATABASE).is_dir() {
            out.panoramas.extend(read_pitts_folder(&input.join(PITTS_DATABASE), utm_zone)?);
        } else if input.file_name().is_some_and(|n| n == PITTS_DATABASE) {
            out.panoramas.extend(read_pitts_folder(input, utm_zone)?);
        } else if input.is_dir() {
            for path in image_files(input)? {
                out.panoramas.push(from_image_metadata(&path)?);
            }
        } else {
            bail!("{} is neither a panorama file nor a folder", input.display());
        }
    }
    Ok(out)
}

fn image_files(dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = fs::read_dir(dir)
        .with_context(|| format!("listing {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.is_file()
                && p.extension()
                    .and_then(|e| e.to_str())
                    .is_some_and(|e| crate::image_kind::FOLDER_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
        })
        .collect();
    files.sort();
    Ok(files)
}

/// A manifest's columns, each with the other names it is accepted under (`gallery.csv` style and
/// the long spellings). Any other column is an error, so `latitude` is never silently ignored.
const COLUMNS: [(&str, &[&str]); 8] = [
    ("file", &[]),
    ("lat", &[]),
    ("lon", &[]),
    ("heading_deg", &[]),
    ("captured_at", &["capture_date"]),
    ("external_id", &["id"]),
    ("h_coverage_deg", &["horizontal_coverage_deg"]),
    ("v_coverage_deg", &["vertical_coverage_deg"]),
];

/// Columns that describe a panorama for people and are read past: those of the benchmark's
/// `gallery.csv` (which `index` reads directly, through the `id` and `capture_date` aliases), and
/// notes. Anything else unknown is an error.
const IGNORED_COLUMNS: [&str; 6] = ["scene", "source_repo", "source_path", "license", "notes", "comment"];

/// The column meant by a common name that is not one of ours, for the error's hint.
fn meant(column: &str) -> Option<&'static str> {
    match column.to_ascii_lowercase().as_str() {
        "latitude" | "y" => Some("lat"),
        "longitude" | "lng" | "long" | "x" => Some("lon"),
        "heading" | "bearing" | "yaw" | "heading_degrees" => Some("heading_deg"),
        "path" | "filename" | "file_name" | "image" => Some("file"),
        "date" | "datetime" | "timestamp" | "time" => Some("captured_at"),
        _ => None,
    }
}

/// The manifest's columns as the error lists them.
fn expected_columns() -> String {
    let names: Vec<String> = COLUMNS
        .iter()
        .map(|(name, aliases)| match aliases {
            [] => (*name).to_string(),
            _ => format!("{name} (or {})", aliases.join(", ")),
        })
        .collect();
    names.join(", ")
}

/// Reads a manifest and fails on its first bad row; see [`read_manifest_rows`].
pub fn read_manifest(path: &Path) -> anyhow::Result<Vec<SourcePanorama>> {
    let manifest = read_manifest_rows(path)?;
    if let Some(row) = manifest.rejected.first() {
        bail!("{row}");
    }
    Ok(manifest.panoramas)
}

/// Reads a manifest (`file` paths are relative to its folder). A bad header is an error; a bad row
/// is skipped and returned in [`Scan::rejected`] with its line.
pub fn read_manifest_rows(path: &Path) -> anyhow::Result<Scan> {
    let dir = path.parent().unwrap_or(Path::new("."));
    let mut table = CsvTable::open(path)?;
    for name in table.headers().filter(|h| !h.is_empty() && !IGNORED_COLUMNS.contains(h)) {
        if !COLUMNS.iter().any(|(column, aliases)| *column == name || aliases.contains(&name)) {
            let hint = meant(name).map(|m| format!(" (did you mean `{m}`?)")).unwrap_or_default();
            bail!(
                "{}: unknown column `{name}`{hint}; the columns are {} (and, read past, {})",
                path.display(),
                expected_columns(),
                IGNORED_COLUMNS.join(", ")
            );
        }
    }
    let column = |name: &str| {
        let (_, aliases) = COLUMNS.iter().find(|(c, _)| *c == name).expect("a listed column");
        table.column(name, aliases)
    };
    let columns = Columns {
        file: column("file").with_context(|| {
            format!("{} has no `file` column; the columns are {}", path.display(), expected_columns())
        })?,
        position: table.position_columns()?,
        heading: column("heading_deg"),
        captured_at: column("captured_at"),
        external_id: column("external_id"),
        h_coverage: column("h_coverage_deg"),
        v_coverage: column("v_coverage_deg"),
    };
    let mut out = Scan::default();
    while let Some(row) = table.next_row()? {
        let rejected = match row {
            Ok(row) => match columns.panorama(&row, dir) {
                Ok(panorama) => {
                    out.panoramas.push(panorama);
                    continue;
                }
                Err(e) => RejectedRow { manifest: path.to_path_buf(), line: row.line, error: format!("{e:#}") },
            },
            Err(bad) => RejectedRow { manifest: path.to_path_buf(), line: bad.line, error: bad.error },
        };
        out.rejected.push(rejected);
    }
    Ok(out)
}

/// Where each of the manifest's columns is.
struct Columns {
    file: usize,
    position: Option<(usize, usize)>,
    heading: Option<usize>,
    captured_at: Option<usize>,
    external_id: Option<usize>,
    h_coverage: Option<usize>,
    v_coverage: Option<usize>,
}

impl Columns {
    /// One row as a panorama, or why it is not one.
    fn panorama(&self, row: &CsvRow, dir: &Path) -> anyhow::Result<SourcePanorama> {
        let file = row.text(Some(self.file)).context("empty file")?;
        let coverage =
            match (row.number(self.h_coverage, "h_coverage_deg")?, row.number(self.v_coverage, "v_coverage_deg")?) {
                (Some(h), Some(v)) => Some(Coverage::new(h, v)?),
                (None, None) => None,
                _ => bail!("h_coverage_deg and v_coverage_deg must be given together"),
            };
        Ok(SourcePanorama {
            path: dir.join(file),
            meta: PanoramaMeta {
                external_id: row.text(self.external_id).map(str::to_owned),
                position: row.position(self.position)?,
                heading_deg: row.number(self.heading, "heading_deg")?.map(|h| h.rem_euclid(360.0)),
                captured_at: row.text(self.captured_at).map(crate::capture_time::normalize).transpose()?,
                coverage,
            },
        })
    }
}

/// Reads a Pitts250k-P2E folder: coordinates from the names, the UTM zone from the names or `zone`.
pub fn read_pitts_folder(dir: &Path, zone: Option<UtmZone>) -> anyhow::Result<Vec<SourcePanorama>> {
    image_files(dir)?.into_iter().map(|path| pitts_panorama(&path, zone)).collect()
}

/// Parses `@easting@northing@zone@band@...@.jpg` (zone and band may be absent if `zone` is given).
pub fn pitts_panorama(path: &Path, zone: Option<UtmZone>) -> anyhow::Result<SourcePanorama> {
    let (easting, northing, named_zone) = parse_pitts_name(path)?;
    let zone = named_zone.or(zone).with_context(|| {
        format!("{} names no UTM zone; give one with --utm-zone (Pittsburgh is 17T)", path.display())
    })?;
    let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or_default().to_owned();
    Ok(SourcePanorama {
        path: path.to_path_buf(),
        meta: PanoramaMeta {
            external_id: Some(stem),
            position: Some(geo::utm_to_wgs84(zone, easting, northing)),
            ..Default::default()
        },
    })
}

/// The UTM easting, northing and (when named) zone in a Pitts250k-style file name.
pub fn parse_pitts_name(path: &Path) -> anyhow::Result<(f64, f64, Option<UtmZone>)> {
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or_default();
    let fields: Vec<&str> = name.split('@').collect();
    let bad = || format!("{name:?} is not a Pitts250k-P2E name (@utm_east@utm_north@...@.jpg)");
    if fields.len() < 4 || !fields[0].is_empty() {
        bail!(bad());
    }
    let easting: f64 = fields[1].parse().with_context(bad)?;
    let northing: f64 = fields[2].parse().with_context(bad)?;
    let zone = match (fields.get(3), fields.get(4)) {
        (Some(number), Some(band)) if !number.is_empty() && !band.is_empty() => {
            UtmZone::parse(&format!("{number}{band}")).ok()
        }
        _ => None,
    };
    Ok((easting, northing, zone))
}

/// EXIF GPS and date, and the XMP GPano heading, of a panorama file.
pub fn from_image_metadata(path: &Path) -> anyhow::Result<SourcePanorama> {
    let bytes = fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let mut source = SourcePanorama { path: path.to_path_buf(), ..Default::default() };
    if let Ok(exif) = exif::Reader::new().read_from_container(&mut std::io::Cursor::new(&bytes)) {
        source.meta.position = exif_position(&exif);
        source.meta.captured_at = exif_captured_at(&exif, path);
    }
    source.meta.heading_deg = xmp_number(&bytes, "GPano:PoseHeadingDegrees").map(|h| h.rem_euclid(360.0));
    Ok(source)
}

/// `DateTimeOriginal` (with `OffsetTimeOriginal` when present) in the stored form. A value that is
/// no date is logged and left out: the panorama is still worth indexing.
fn exif_captured_at(exif: &exif::Exif, path: &Path) -> Option<String> {
    let ascii = |tag| match exif.get_field(tag, exif::In::PRIMARY).map(|f| &f.value) {
        Some(exif::Value::Ascii(parts)) => parts.first().map(|p| String::from_utf8_lossy(p).into_owned()),
        _ => None,
    };
    let date_time = ascii(exif::Tag::DateTimeOriginal)?;
    let offset = ascii(exif::Tag::OffsetTimeOriginal);
    match crate::capture_time::from_exif(&date_time, offset.as_deref()) {
        Ok(stored) => Some(stored),
        Err(e) => {
            tracing::warn!(file = %path.display(), error = %format!("{e:#}"), "EXIF capture time left out");
            None
        }
    }
}

fn exif_position(exif: &exif::Exif) -> Option<(f64, f64)> {
    let degrees = |tag, reference, negative: &[u8]| -> Option<f64> {
        let field = exif.get_field(tag, exif::In::PRIMARY)?;
        let exif::Value::Rational(parts) = &field.value else { return None };
        let [d, m, s] = parts.get(..3)? else { return None };
        let value = d.to_f64() + m.to_f64() / 60.0 + s.to_f64() / 3600.0;
        let sign = match exif.get_field(reference, exif::In::PRIMARY).map(|f| &f.value) {
            Some(exif::Value::Ascii(v))
                if v.first().is_some_and(|r| negative.contains(&r.first().copied().unwrap_or(0))) =>
            {
                -1.0
            }
            _ => 1.0,
        };
        value.is_finite().then_some(sign * value)
    };
    let lat = degrees(exif::Tag::GPSLatitude, exif::Tag::GPSLatitudeRef, b"S")?;
    let lon = degrees(exif::Tag::GPSLongitude, exif::Tag::GPSLongitudeRef, b"W")?;
    geo::is_wgs84((lat, lon)).then_some((lat, lon))
}

/// A number in the XMP packet, written as an element (`<X>1.5</X>`) or an attribute (`X="1.5"`).
fn xmp_number(bytes: &[u8], name: &str) -> Option<f64> {
    // XMP sits in an APP1 segment near the start; scanning the first 256 KiB finds it.
    let head = &bytes[..bytes.len().min(256 * 1024)];
    let text = String::from_utf8_lossy(head);
    let element = format!("<{name}>");
    let attribute = format!("{name}=\"");
    let value = if let Some(i) = text.find(&element) {
        let rest = &text[i + element.len()..];
        &rest[..rest.find('<')?]
    } else {
        let i = text.find(&attribute)?;
        let rest = &text[i + attribute.len()..];
        &rest[..rest.find('"')?]
    };
    value.trim().parse().ok().filter(|v: &f64| v.is_finite())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pitts_names_give_utm_and_zone() {
        let path = Path::new("@0585001.41@4477058.02@17@T@040.43983@-079.99775@000000@00@@@@@@pitch1_yaw1@.jpg");
        let (e, n, zone) = parse_pitts_name(path).unwrap();
        assert_eq!((e, n), (585001.41, 4477058.02));
        assert_eq!(zone, Some(UtmZone { number: 17, north: true }));
        let source = pitts_panorama(path, None).unwrap();
        let (lat, lon) = source.meta.position.unwrap();
        // pyproj gives 40.439829, -79.997746 for this easting/northing in zone 17N.
        assert!((lat - 40.439_829).abs() < 1e-6 && (lon + 79.997_746).abs() < 1e-6, "{lat} {lon}");
        assert!(parse_pitts_name(Path::new("pano_0001.jpg")).is_err());
        let bare = Path::new("@585001.41@4477058.02@@@.jpg");
        assert!(pitts_panorama(bare, None).is_err(), "no zone anywhere");
        assert!(pitts_panorama(bare, Some(UtmZone { number: 17, north: true })).is_ok());
    }

    #[test]
    fn manifests_are_read_and_checked() {
        let dir = tempfile::tempdir().unwrap();
        let manifest = dir.path().join(MANIFEST);
        fs::write(
            &manifest,
            "file,lat,lon,heading_deg,captured_at,external_id\na.jpg,48.5,7.7,370,2024-01-01,A\nb.jpg,,,,,\n",
        )
        .unwrap();
        let rows = read_manifest(&manifest).unwrap();
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[0].meta.position, Some((48.5, 7.7)));
        assert_eq!(rows[0].meta.heading_deg, Some(10.0));
        assert_eq!(rows[0].meta.external_id.as_deref(), Some("A"));
        assert_eq!(rows[1], SourcePanorama { path: dir.path().join("b.jpg"), ..Default::default() });
        fs::write(&manifest, "file,h_coverage_deg,v_coverage_deg\na.jpg,180,90\nb.jpg,,\n").unwrap();
        let rows = read_manifest(&manifest).unwrap();
        assert_eq!(rows[0].meta.coverage, Some(Coverage { horizontal_deg: 180.0, vertical_deg: 90.0 }));
        assert_eq!(rows[1].meta.coverage, None);
        fs::write(&manifest, "file,horizontal_coverage_deg,vertical_coverage_deg\na.jpg,360,60\n").unwrap();
        assert_eq!(read_manifest(&manifest).unwrap()[0].meta.coverage.map(|c| c.vertical_deg), Some(60.0));
        fs::write(&manifest, "file,h_coverage_deg,v_coverage_deg\na.jpg,180,\n").unwrap();
        assert!(read_manifest(&manifest).unwrap_err().to_string().contains("together"));
        fs::write(&manifest, "file,h_coverage_deg,v_coverage_deg\na.jpg,400,90\n").unwrap();
        assert!(format!("{:#}", read_manifest(&manifest).unwrap_err()).contains("coverage must be"));
        fs::write(&manifest, "file,lat,lon\na.jpg,95,7\n").unwrap();
        assert!(read_manifest(&manifest).is_err(), "latitude out of range");
        fs::write(&manifest, "file,lat,lon\na.jpg,48,\n").unwrap();
        assert!(read_manifest(&manifest).is_err(), "half a position");
    }

    #[test]
    fn an_unknown_column_is_an_error_that_lists_the_columns() {
        let dir = tempfile::tempdir().unwrap();
        let manifest = dir.path().join(MANIFEST);
        // `latitude,longitude` used to be read as "no GPS" without a word.
        fs::write(&manifest, "file,latitude,longitude\na.jpg,48.5,7.7\n").unwrap();
        let err = read_manifest_rows(&manifest).unwrap_err().to_string();
        assert!(err.contains("unknown column `latitude` (did you mean `lat`?)"), "{err}");
        assert!(err.contains("file, lat, lon, heading_deg, captured_at (or capture_date)"), "{err}");
        fs::write(&manifest, "path,lat,lon\na.jpg,48.5,7.7\n").unwrap();
        assert!(read_manifest_rows(&manifest).unwrap_err().to_string().contains("did you mean `file`?"));
        // A trailing comma (an empty header cell) is no column; the benchmark's gallery.csv reads.
        fs::write(&manifest, "file,lat,lon,\na.jpg,48.5,7.7,\n").unwrap();
        assert_eq!(read_manifest_rows(&manifest).unwrap().panoramas.len(), 1);
        fs::write(
            &manifest,
            "id,file,lat,lon,heading_deg,capture_date,scene,source_repo,source_path,license\n\
             pano_0001,images/pano_0001.jpg,,,,2019-05,street,r,p,CC-BY\n",
        )
        .unwrap();
        let rows = read_manifest_rows(&manifest).unwrap();
        assert!(rows.rejected.is_empty(), "{:?}", rows.rejected);
        assert_eq!(rows.panoramas[0].meta.captured_at.as_deref(), Some("2019-05"));
        assert_eq!(rows.panoramas[0].meta.external_id.as_deref(), Some("pano_0001"));
    }

    #[test]
    fn a_bad_row_is_skipped_with_its_file_and_line_and_the_rest_is_read() {
        let dir = tempfile::tempdir().unwrap();
        let manifest = dir.path().join(MANIFEST);
        fs::write(
            &manifest,
            "file,lat,lon,captured_at\n\
             a.jpg,48.5,7.7,2021:07:29 11:16:42\n\
             b.jpg,north,7.7,\n\
             c.jpg,48.5,7.7,2021-07-29T11:16:42+0200\n\
             d.jpg,48.5,7.7,last tuesday\n\
             e.jpg,48.5\n\
             f.jpg,95,7.7,\n\
             g.jpg,,,2021-07-29\n",
        )
        .unwrap();
        let rows = read_manifest_rows(&manifest).unwrap();
        let files: Vec<_> = rows.panoramas.iter().map(|p| p.path.file_name().unwrap().to_str().unwrap()).collect();
        assert_eq!(files, ["a.jpg", "c.jpg", "g.jpg"]);
        let stored: Vec<_> = rows.panoramas.iter().map(|p| p.meta.captured_at.as_deref()).collect();
        assert_eq!(stored, [Some("2021-07-29T11:16:42"), Some("2021-07-29T11:16:42+02:00"), Some("2021-07-29")]);
        let lines: Vec<u64> = rows.rejected.iter().map(|r| r.line).collect();
        assert_eq!(lines, [3, 5, 6, 7]);
        let text: Vec<String> = rows.rejected.iter().map(ToString::to_string).collect();
        let at = |line| format!("{} line {line}: ", manifest.display());
        assert!(text[0].starts_with(&at(3)) && text[0].contains("bad lat \"north\""), "{}", text[0]);
        assert!(text[1].starts_with(&at(5)) && text[1].contains("is not a date"), "{}", text[1]);
        assert!(text[2].starts_with(&at(6)) && text[2].contains("2 fields where the header has 4"), "{}", text[2]);
        assert!(text[3].starts_with(&at(7)) && text[3].contains("out of range"), "{}", text[3]);
        // `scan` passes the rejections on; `discover` (every row needed) stops at the first.
        let scanned = scan(&[dir.path().to_path_buf()], None).unwrap();
        assert_eq!((scanned.panoramas.len(), scanned.rejected.len()), (3, 4));
        assert!(discover(&[dir.path().to_path_buf()], None).unwrap_err().to_string().contains(&at(3)));
    }

    #[test]
    fn xmp_heading_in_element_or_attribute_form() {
        assert_eq!(
            xmp_number(b"..<GPano:PoseHeadingDegrees>12.5</GPano:PoseHeadingDegrees>", "GPano:PoseHeadingDegrees"),
            Some(12.5)
        );
        assert_eq!(xmp_number(b"x GPano:PoseHeadingDegrees=\"270\" y", "GPano:PoseHeadingDegrees"), Some(270.0));
        assert_eq!(xmp_number(b"nothing", "GPano:PoseHeadingDegrees"), None);
    }
}
