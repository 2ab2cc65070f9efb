//! The one CSV reader behind the indexer's manifests and eval's query lists: the same trimming,
//! the same line numbers and the same checks of numbers and coordinates, so a row one of them
//! accepts the other does not read differently (a `lat` without its `lon`, a NaN, a latitude of
//! 95 are refused by both).

use std::fs::File;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};

/// An open CSV file with a header row.
pub(crate) struct CsvTable {
    path: PathBuf,
    headers: csv::StringRecord,
    reader: csv::Reader<File>,
}

/// A row that cannot be read at all (a field too many, not UTF-8); the next one still can.
pub(crate) struct MalformedRow {
    pub line: u64,
    pub error: String,
}

/// One data row, and its 1-based line as an editor shows it (the header is line 1).
pub(crate) struct CsvRow {
    pub line: u64,
    record: csv::StringRecord,
}

impl CsvTable {
    pub(crate) fn open(path: &Path) -> anyhow::Result<Self> {
        let mut reader = csv::ReaderBuilder::new()
            .trim(csv::Trim::All)
            .from_path(path)
            .with_context(|| format!("opening {}", path.display()))?;
        let headers = reader.headers().with_context(|| format!("reading the header of {}", path.display()))?.clone();
        Ok(Self { path: path.to_path_buf(), headers, reader })
    }

    pub(crate) fn headers(&self) -> impl Iterator<Item = &str> {
        self.headers.iter()
    }

    /// The first column called `name` or one of its `aliases`.
    pub(crate) fn column(&self, name: &str, aliases: &[&str]) -> Option<usize> {
        self.headers.iter().position(|h| h == name || aliases.contains(&h))
    }

    /// The `lat` and `lon` columns: both, or neither.
    pub(crate) fn position_columns(&self) -> anyhow::Result<Option<(usize, usize)>> {
        match (self.column("lat", &[]), self.column("lon", &[])) {
            (Some(lat), Some(lon)) => Ok(Some((lat, lon))),
            (None, None) => Ok(None),
            _ => bail!("{} has only one of `lat` and `lon`", self.path.display()),
        }
    }

    /// The next row; `Ok(None)` at the end. A malformed row is `Ok(Some(Err(..)))`, readable past;
    /// a broken file (I/O) ends the table with `Err`.
    pub(crate) fn next_row(&mut self) -> anyhow::Result<Option<Result<CsvRow, MalformedRow>>> {
        let line = self.reader.position().line();
        let mut record = csv::StringRecord::new();
        match self.reader.read_record(&mut record) {
            Ok(false) => Ok(None),
            Ok(true) => Ok(Some(Ok(CsvRow { line, record }))),
            Err(e) if matches!(e.kind(), csv::ErrorKind::Io(_)) => {
                Err(e).with_context(|| format!("reading {}", self.path.display()))
            }
            Err(e) => Ok(Some(Err(MalformedRow { line, error: malformed(&e) }))),
        }
    }
}

/// A csv error without the position the row's line already gives.
fn malformed(err: &csv::Error) -> String {
    match err.kind() {
        csv::ErrorKind::UnequalLengths { expected_len, len, .. } => {
            format!("{len} fields where the header has {expected_len}")
        }
        csv::ErrorKind::Utf8 { .. } => "not UTF-8 text".to_string(),
        _ => err.to_string(),
    }
}

impl CsvRow {
    /// The field in `col`, if the column exists and the field is not empty.
    pub(crate) fn text(&self, col: Option<usize>) -> Option<&str> {
        col.and_then(|c| self.record.get(c)).filter(|v| !v.is_empty())
    }

    /// The field in `col` as a finite number; `what` names it in the error.
    pub(crate) fn number(&self, col: Option<usize>, what: &str) -> anyhow::Result<Option<f64>> {
        self.text(col)
            .map(|v| match v.parse::<f64>() {
                Ok(n) if n.is_finite() => Ok(n),
                _ => bail!("bad {what} {v:?}: not a number"),
            })
            .transpose()
    }

    /// WGS84 `(lat, lon)` from the [`CsvTable::position_columns`]: both fields or neither, in range.
    pub(crate) fn position(&self, columns: Option<(usize, usize)>) -> anyhow::Result<Option<(f64, f64)>> {
        let Some((lat, lon)) = columns else { return Ok(None) };
        match (self.number(Some(lat), "lat")?, self.number(Some(lon), "lon")?) {
            (Some(lat), Some(lon)) if crate::geo::is_wgs84((lat, lon)) => Ok(Some((lat, lon))),
            (Some(lat), Some(lon)) => bail!("lat/lon ({lat}, {lon}) out of range"),
            (None, None) => Ok(None),
            _ => bail!("lat and lon must be given together"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows(text: &str) -> (CsvTable, tempfile::TempDir) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.csv");
        std::fs::write(&path, text).unwrap();
        (CsvTable::open(&path).unwrap(), dir)
    }

    #[test]
    fn positions_are_both_or_neither_finite_and_in_range() {
        let (mut table, _dir) = rows("file, lat ,lon\na, 48.5 ,7.7\nb,,\nc,48.5,\nd,95,7\ne,NaN,7\nf,1,2,3\ng,1,2\n");
        let columns = table.position_columns().unwrap();
        let mut seen = Vec::new();
        while let Some(row) = table.next_row().unwrap() {
            seen.push(match row {
                Ok(row) => match row.position(columns) {
                    Ok(p) => format!("{} {p:?}", row.line),
                    Err(e) => format!("{} {e}", row.line),
                },
                Err(bad) => format!("{} {}", bad.line, bad.error),
            });
        }
        assert_eq!(
            seen,
            [
                "2 Some((48.5, 7.7))",
                "3 None",
                "4 lat and lon must be given together",
                "5 lat/lon (95, 7) out of range",
                "6 bad lat \"NaN\": not a number",
                "7 4 fields where the header has 3",
                "8 Some((1.0, 2.0))",
            ]
        );
    }

    #[test]
    fn a_lat_column_without_a_lon_column_is_refused() {
        let (table, _dir) = rows("file,lat\na,1\n");
        assert!(table.position_columns().unwrap_err().to_string().contains("only one of `lat` and `lon`"));
    }
}
