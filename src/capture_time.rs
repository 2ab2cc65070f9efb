//! When a panorama was captured, in one spelling whatever the source wrote.
//!
//! Cameras write EXIF's `YYYY:MM:DD HH:MM:SS` (local time, the offset in a tag of its own), map
//! providers RFC 3339 (`2021-07-29T11:16:42Z`), spreadsheets `2021-07-29 11:16:42` or a bare
//! date (or only a month or a year: the benchmark's `gallery.csv` has `2019-05`). Stored as they
//! came, the catalog held all of them and neither sorting nor comparing worked. [`normalize`]
//! checks the value and spells it as ISO 8601's extended form at the precision it was given:
//! `YYYY`, `YYYY-MM`, `YYYY-MM-DD`, or `YYYY-MM-DDTHH:MM:SS[.fff]` followed by `Z` or `±HH:MM`
//! when the offset is known. Nothing is invented: a time without an offset stays local, a date
//! stays a date.

use anyhow::{Context, bail};

// A date's text is the client's (an upload field): quoted at most 64 characters.
use crate::api::error::clip;

/// Checks `text` and returns it in the stored form (see the module docs). Accepts `YYYY`,
/// `YYYY-MM`, `YYYY-MM-DD`, EXIF's `YYYY:MM:DD HH:MM:SS`, and
/// `YYYY-MM-DD[T ]HH:MM:SS[.fff][Z|±HH:MM|±HHMM]`.
pub fn normalize(text: &str) -> anyhow::Result<String> {
    parse(text.trim()).with_context(|| {
        format!(
            "captured_at {:?} is not a date: expected RFC 3339 (2021-07-29T11:16:42Z), EXIF (2021:07:29 \
             11:16:42) or a date (2021-07-29)",
            clip(text)
        )
    })
}

/// EXIF's `DateTimeOriginal` and, when the camera wrote it, `OffsetTimeOriginal` (`+02:00`).
pub fn from_exif(date_time: &str, offset: Option<&str>) -> anyhow::Result<String> {
    match offset.map(str::trim).filter(|o| !o.is_empty()) {
        Some(offset) => normalize(&format!("{} {offset}", date_time.trim())),
        None => normalize(date_time),
    }
}

fn parse(text: &str) -> anyhow::Result<String> {
    // ASCII only, so every slice below falls on a character boundary.
    if !text.is_ascii() {
        bail!("not an ASCII date");
    }
    // Reduced precision: a year, or a year and a month.
    match text.len() {
        4 => return Ok(format!("{:04}", digits(text)?)),
        7 if text.as_bytes()[4] == b'-' => {
            let (year, month) = (digits(&text[0..4])?, digits(&text[5..7])?);
            if !(1..=12).contains(&month) {
                bail!("no such month");
            }
            return Ok(format!("{year:04}-{month:02}"));
        }
        0..10 => bail!("too short for a date"),
        _ => {}
    }
    let bytes = text.as_bytes();
    // The date: `-` separators, or EXIF's `:` (then a time must follow).
    let exif = bytes[4] == b':' && bytes[7] == b':';
    if !exif && (bytes[4] != b'-' || bytes[7] != b'-') {
        bail!("no YYYY-MM-DD date");
    }
    let year = digits(&text[0..4])?;
    let month = digits(&text[5..7])?;
    let day = digits(&text[8..10])?;
    if !(1..=12).contains(&month) || day == 0 || day > days_in_month(year, month) {
        bail!("no such day");
    }
    let date = format!("{year:04}-{month:02}-{day:02}");
    let rest = &text[10..];
    if rest.is_empty() {
        if exif {
            bail!("an EXIF date without its time");
        }
        return Ok(date);
    }
    let Some(rest) = rest.strip_prefix(['T', 't', ' ']) else { bail!("expected T or a space after the date") };
    if rest.len() < 8 || rest.as_bytes()[2] != b':' || rest.as_bytes()[5] != b':' {
        bail!("no HH:MM:SS time");
    }
    let (hour, minute, second) = (digits(&rest[0..2])?, digits(&rest[3..5])?, digits(&rest[6..8])?);
    // 60: a leap second, which RFC 3339 allows.
    if hour > 23 || minute > 59 || second > 60 {
        bail!("no such time");
    }
    let mut out = format!("{date}T{hour:02}:{minute:02}:{second:02}");
    let mut rest = &rest[8..];
    if let Some(fraction) = rest.strip_prefix('.') {
        let len = fraction.bytes().take_while(u8::is_ascii_digit).count();
        if len == 0 {
            bail!("a '.' without fraction digits");
        }
        out.push('.');
        out.push_str(&fraction[..len]);
        rest = &fraction[len..];
    }
    out.push_str(&offset(rest.trim_start())?);
    Ok(out)
}

/// `""` (local time), `Z`, `±HH:MM` or `±HHMM`, spelled `""`, `Z` or `±HH:MM`.
fn offset(text: &str) -> anyhow::Result<String> {
    if text.is_empty() {
        return Ok(String::new());
    }
    if text.eq_ignore_ascii_case("z") {
        return Ok("Z".into());
    }
    let (sign, rest) = text.split_at(1);
    if sign != "+" && sign != "-" {
        bail!("unexpected {:?} after the time", clip(text));
    }
    let (hours, minutes) = match rest.len() {
        5 if rest.as_bytes()[2] == b':' => (&rest[0..2], &rest[3..5]),
        4 => (&rest[0..2], &rest[2..4]),
        _ => bail!("offset {:?} is not ±HH:MM", clip(text)),
    };
    let (hours, minutes) = (digits(hours)?, digits(minutes)?);
    if hours > 23 || minutes > 59 {
        bail!("offset {:?} out of range", clip(text));
    }
    Ok(format!("{sign}{hours:02}:{minutes:02}"))
}

fn digits(text: &str) -> anyhow::Result<u32> {
    if text.is_empty() || !text.bytes().all(|b| b.is_ascii_digit()) {
        bail!("{:?} is not a number", clip(text));
    }
    Ok(text.parse()?)
}

fn days_in_month(year: u32, month: u32) -> u32 {
    match month {
        2 if year.is_multiple_of(4) && (!year.is_multiple_of(100) || year.is_multiple_of(400)) => 29,
        2 => 28,
        4 | 6 | 9 | 11 => 30,
        _ => 31,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_accepted_spelling_becomes_one_form() {
        for (input, stored) in [
            ("2021:07:29 11:16:42", "2021-07-29T11:16:42"),
            ("2021-07-29T11:16:42Z", "2021-07-29T11:16:42Z"),
            ("2021-07-29t11:16:42z", "2021-07-29T11:16:42Z"),
            ("2021-07-29 11:16:42", "2021-07-29T11:16:42"),
            ("2021-07-29T11:16:42.250+0200", "2021-07-29T11:16:42.250+02:00"),
            (" 2021-07-29T11:16:42-05:00 ", "2021-07-29T11:16:42-05:00"),
            ("2024-02-29", "2024-02-29"),
            ("2019-05", "2019-05"),
            ("2019", "2019"),
            ("2021-07-29T11:16:42.123456", "2021-07-29T11:16:42.123456"),
        ] {
            assert_eq!(normalize(input).unwrap(), stored, "{input:?}");
        }
        assert_eq!(from_exif("2021:07:29 11:16:42", Some("+02:00")).unwrap(), "2021-07-29T11:16:42+02:00");
        assert_eq!(from_exif("2021:07:29 11:16:42", Some("  ")).unwrap(), "2021-07-29T11:16:42");
    }

    #[test]
    fn what_is_not_a_date_is_refused_with_the_forms_it_could_take() {
        for input in [
            "yesterday",
            "2023-02-29",
            "2021-13-01",
            "2021:07:29",
            "2021-07-29T25:00:00",
            "29/07/2021",
            "2021-07-29Tx",
            "2019-13",
            "19",
        ] {
            let err = normalize(input).unwrap_err().to_string();
            assert!(err.contains("RFC 3339") && err.contains(input), "{input:?}: {err}");
        }
    }
}
