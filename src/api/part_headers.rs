//! A bound on a form's preamble and on each part's header block, checked on the body as it streams.
//!
//! Why: multer looks for a part's blank line (`\r\n\r\n`) by scanning its whole buffer again each
//! time bytes arrive, so a header block that never ends costs time quadratic in its length (a
//! 15 MiB one in 4 KiB pieces took 4.4 s of CPU, the same bytes as part data 0.2 s). The preamble
//! before the first boundary is scanned the same way. [`bounded`] follows multer's reading of the
//! form (boundary, `--` or padding and CRLF, headers, data up to `\r\n--boundary`) and fails the
//! stream once either passes [`MAX_PART_HEADER_BYTES`]; whatever multer would refuse itself is
//! passed through unchecked.

use std::pin::Pin;
use std::task::{Context, Poll};

use axum::body::Bytes;
use futures_util::Stream;

/// The longest preamble, and the longest header block of one part (from the end of its boundary
/// to the end of its blank line).
pub const MAX_PART_HEADER_BYTES: usize = 8 << 10;

/// The error the bounded stream ends with; upload.rs finds it among the causes of multer's error.
#[derive(Debug, thiserror::Error)]
#[error("a part's header block (or the preamble) is longer than {MAX_PART_HEADER_BYTES} bytes")]
pub struct PartHeadersTooLong;

/// `body` failing with [`PartHeadersTooLong`] once the form it carries passes the bound.
pub fn bounded<S>(body: S, boundary: &str) -> Bounded<S> {
    Bounded { inner: body, scanner: Scanner::new(boundary), failed: false }
}

pub struct Bounded<S> {
    inner: S,
    scanner: Scanner,
    failed: bool,
}

impl<S> Stream for Bounded<S>
where
    S: Stream<Item = Result<Bytes, axum::Error>> + Unpin,
{
    type Item = Result<Bytes, axum::Error>;

    fn poll_next(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Self::Item>> {
        if self.failed {
            return Poll::Ready(None);
        }
        let item = std::task::ready!(Pin::new(&mut self.inner).poll_next(cx));
        if let Some(Ok(chunk)) = &item
            && let Err(err) = self.scanner.feed(chunk)
        {
            self.failed = true;
            return Poll::Ready(Some(Err(axum::Error::new(err))));
        }
        Poll::Ready(item)
    }
}

/// Where in the form the next byte is, as multer reads it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Stage {
    /// Before the first `--boundary`.
    Preamble,
    /// Just after a `--boundary`: `--` ends the form, else padding (spaces, tabs) and CRLF.
    AfterBoundary,
    /// After one `-` there: a second ends the form.
    Dash,
    Padding,
    /// After the CR of the CRLF that ends the boundary line.
    Cr,
    /// A part's header lines, up to the blank line.
    Headers,
    /// A part's data, up to `\r\n--boundary`.
    Data,
    /// After the end of the form, or after something multer refuses: nothing more to bound.
    Done,
}

struct Scanner {
    stage: Stage,
    first_boundary: Finder,
    next_boundary: Finder,
    blank_line: Finder,
    /// Bytes of the current bounded stretch (the preamble, or a boundary line plus its headers).
    counted: usize,
}

impl Scanner {
    fn new(boundary: &str) -> Self {
        Self {
            stage: Stage::Preamble,
            first_boundary: Finder::new(format!("--{boundary}").into_bytes()),
            next_boundary: Finder::new(format!("\r\n--{boundary}").into_bytes()),
            blank_line: Finder::new(b"\r\n\r\n".to_vec()),
            counted: 0,
        }
    }

    fn feed(&mut self, mut chunk: &[u8]) -> Result<(), PartHeadersTooLong> {
        while !chunk.is_empty() {
            let used = match self.stage {
                Stage::Preamble | Stage::Headers => {
                    let (finder, next) = match self.stage {
                        Stage::Preamble => (&mut self.first_boundary, Stage::AfterBoundary),
                        _ => (&mut self.blank_line, Stage::Data),
                    };
                    match finder.find_end(chunk) {
                        Some(end) => {
                            self.count(end)?;
                            self.enter(next);
                            end
                        }
                        None => {
                            self.count(chunk.len())?;
                            chunk.len()
                        }
                    }
                }
                Stage::Data => match self.next_boundary.find_end(chunk) {
                    Some(end) => {
                        self.enter(Stage::AfterBoundary);
                        end
                    }
                    None => chunk.len(),
                },
                Stage::AfterBoundary | Stage::Dash | Stage::Padding | Stage::Cr => {
                    self.count(1)?;
                    self.stage = match (self.stage, chunk[0]) {
                        (Stage::AfterBoundary, b'-') => Stage::Dash,
                        (Stage::AfterBoundary | Stage::Padding, b' ' | b'\t') => Stage::Padding,
                        (Stage::AfterBoundary | Stage::Padding, b'\r') => Stage::Cr,
                        (Stage::Cr, b'\n') => Stage::Headers,
                        // `--` (the end), or what multer refuses.
                        _ => Stage::Done,
                    };
                    1
                }
                Stage::Done => return Ok(()),
            };
            chunk = &chunk[used..];
        }
        Ok(())
    }

    /// A new stage: its finder starts afresh; a boundary line starts a new bounded stretch.
    fn enter(&mut self, stage: Stage) {
        self.stage = stage;
        match stage {
            Stage::AfterBoundary => {
                self.counted = 0;
                self.blank_line.reset();
            }
            Stage::Data => self.next_boundary.reset(),
            _ => {}
        }
    }

    fn count(&mut self, bytes: usize) -> Result<(), PartHeadersTooLong> {
        self.counted += bytes;
        if self.counted > MAX_PART_HEADER_BYTES { Err(PartHeadersTooLong) } else { Ok(()) }
    }
}

/// Finds a pattern in a stream of chunks, matches across chunk borders included.
struct Finder {
    pattern: Vec<u8>,
    /// The last `pattern.len() - 1` bytes scanned (fewer at the start): a match may begin there.
    tail: Vec<u8>,
}

impl Finder {
    fn new(pattern: Vec<u8>) -> Self {
        Self { pattern, tail: Vec::new() }
    }

    fn reset(&mut self) {
        self.tail.clear();
    }

    /// Where in `chunk` the first match (counting the bytes scanned before) ends, or None.
    fn find_end(&mut self, chunk: &[u8]) -> Option<usize> {
        let keep = self.pattern.len() - 1;
        // A match that starts in the tail ends within the chunk's first `keep` bytes.
        let mut joined = self.tail.clone();
        joined.extend_from_slice(&chunk[..chunk.len().min(keep)]);
        let found = memchr::memmem::find(&joined, &self.pattern)
            .map(|at| at + self.pattern.len() - self.tail.len())
            .or_else(|| memchr::memmem::find(chunk, &self.pattern).map(|at| at + self.pattern.len()));
        if found.is_some() {
            self.tail.clear();
        } else {
            let start = joined.len().saturating_sub(keep);
            self.tail =
                if chunk.len() >= keep { chunk[chunk.len() - keep..].to_vec() } else { joined[start..].to_vec() };
        }
        found
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const BOUNDARY: &str = "XyZ-7d1f";

    fn form(parts: &[(&str, &[u8])]) -> Vec<u8> {
        let mut body = b"preamble text\r\n".to_vec();
        for (name, data) in parts {
            body.extend_from_slice(
                format!("--{BOUNDARY}  \r\ncontent-disposition: form-data; name=\"{name}\"\r\n\r\n").as_bytes(),
            );
            body.extend_from_slice(data);
            body.extend_from_slice(b"\r\n");
        }
        body.extend_from_slice(format!("--{BOUNDARY}--\r\n").as_bytes());
        body
    }

    /// Feeds `body` in two pieces split at every point, and in one-byte pieces.
    fn every_split(body: &[u8]) -> Vec<Result<(), ()>> {
        let mut results = Vec::new();
        for split in 0..=body.len() {
            let mut scanner = Scanner::new(BOUNDARY);
            let result = scanner.feed(&body[..split]).and_then(|()| scanner.feed(&body[split..]));
            results.push(result.map_err(|_| ()));
        }
        let mut scanner = Scanner::new(BOUNDARY);
        results.push(body.chunks(1).try_for_each(|b| scanner.feed(b)).map_err(|_| ()));
        results
    }

    #[test]
    fn a_form_with_big_data_and_headers_at_the_limit_passes_at_every_split() {
        // Data that looks like headers without an end, and a boundary that is one byte short.
        let data = [b"\r\n--XyZ-7d1".as_slice(), &[b'h'; 3 * MAX_PART_HEADER_BYTES]].concat();
        // A header block exactly at the limit: boundary-line rest (2 spaces, CRLF) + headers + CRLF CRLF.
        let fixed = "  \r\ncontent-disposition: form-data; name=\"\"\r\n\r\n".len();
        let name = "n".repeat(MAX_PART_HEADER_BYTES - fixed);
        let body = form(&[("lat", b"1.5"), ("image", &data), (&name, b"x")]);
        assert!(every_split(&body).iter().all(Result::is_ok));
    }

    #[test]
    fn a_header_block_one_byte_past_the_limit_fails_at_every_split() {
        let fixed = "  \r\ncontent-disposition: form-data; name=\"\"\r\n\r\n".len();
        let name = "n".repeat(MAX_PART_HEADER_BYTES - fixed + 1);
        let body = form(&[("lat", b"1.5"), (&name, b"x")]);
        assert!(every_split(&body).iter().all(Result::is_err));
    }

    #[test]
    fn headers_that_never_end_fail_once_past_the_limit_not_at_the_end() {
        let mut body = format!("--{BOUNDARY}\r\ncontent-disposition: form-data; name=\"image\"\r\n").into_bytes();
        body.resize(15 << 20, b'h');
        let mut scanner = Scanner::new(BOUNDARY);
        let fed = body.chunks(4096).take_while(|chunk| scanner.feed(chunk).is_ok()).count();
        assert_eq!(fed, MAX_PART_HEADER_BYTES / 4096, "failed at piece {fed}");
    }

    #[test]
    fn a_long_preamble_fails_and_the_epilogue_is_not_bounded() {
        let preamble = vec![b'p'; MAX_PART_HEADER_BYTES + 1];
        assert!(Scanner::new(BOUNDARY).feed(&preamble).is_err());
        let mut body = form(&[("lat", b"1")]);
        body.extend_from_slice(&vec![b'e'; 4 * MAX_PART_HEADER_BYTES]);
        assert!(every_split(&body).iter().all(Result::is_ok));
    }

    #[test]
    fn the_finder_finds_matches_across_borders() {
        let text = b"aaab\r\n\r\nccc";
        for split in 0..=text.len() {
            let mut finder = Finder::new(b"\r\n\r\n".to_vec());
            let end = match finder.find_end(&text[..split]) {
                Some(end) => end,
                None => split + finder.find_end(&text[split..]).expect("found after the split"),
            };
            assert_eq!(end, 8, "split at {split}");
        }
    }
}
