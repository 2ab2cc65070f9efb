//! Progress of long jobs on stderr, one helper for all of them: an `indicatif` bar with rate and ETA
//! when stderr is a terminal, and a plain log line every few seconds when it is not (a log file or CI
//! gets a heartbeat it can read, not a screen of redraws).

use std::io::{IsTerminal, Read};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use indicatif::{HumanBytes, HumanDuration, ProgressBar, ProgressStyle};

/// How often a log line is written when stderr is not a terminal.
pub const LOG_EVERY: Duration = Duration::from_secs(5);

/// What the count counts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Unit {
    /// Items, named in the bar (`panoramas`, `queries`).
    Items(&'static str),
    /// Bytes, shown as KiB/MiB with a byte rate.
    Bytes,
}

/// Where a non-terminal progress line goes: `tracing` in the product, a closure in tests.
type Sink = Box<dyn Fn(&str) + Send + Sync>;

pub struct Progress {
    what: String,
    total: u64,
    unit: Unit,
    mode: Mode,
}

enum Mode {
    Hidden,
    Bar(ProgressBar),
    Log { every: Duration, sink: Sink, state: Mutex<LogState> },
}

struct LogState {
    start: Instant,
    last: Instant,
    position: u64,
    message: String,
}

impl Progress {
    /// Progress of `what` over `total` units: a bar on a terminal, log lines otherwise, nothing when
    /// `enabled` is false.
    pub fn new(what: impl Into<String>, total: u64, unit: Unit, enabled: bool) -> Self {
        if !enabled {
            return Self::hidden();
        }
        if std::io::stderr().is_terminal() {
            Self::bar(what, total, unit)
        } else {
            Self::logging(what, total, unit, LOG_EVERY, Box::new(|line| tracing::info!("{line}")))
        }
    }

    pub fn hidden() -> Self {
        Self { what: String::new(), total: 0, unit: Unit::Items(""), mode: Mode::Hidden }
    }

    fn bar(what: impl Into<String>, total: u64, unit: Unit) -> Self {
        let what = what.into();
        let template = match unit {
            Unit::Bytes => "{prefix} [{bar:30}] {bytes}/{total_bytes} {bytes_per_sec} eta {eta} {msg}".to_string(),
            Unit::Items(name) => {
                format!("{{prefix}} [{{bar:30}}] {{pos}}/{{len}} {name} {{per_sec}} eta {{eta}} {{msg}}")
            }
        };
        let style = ProgressStyle::with_template(&template).expect("a valid template").progress_chars("=> ");
        let bar = ProgressBar::new(total).with_style(style).with_prefix(what.clone());
        Self { what, total, unit, mode: Mode::Bar(bar) }
    }

    /// Log lines through `sink`, at most one per `every` (and one at the end).
    pub fn logging(what: impl Into<String>, total: u64, unit: Unit, every: Duration, sink: Sink) -> Self {
        let now = Instant::now();
        let state = Mutex::new(LogState { start: now, last: now, position: 0, message: String::new() });
        Self { what: what.into(), total, unit, mode: Mode::Log { every, sink, state } }
    }

    /// Counts `n` more units done.
    pub fn inc(&self, n: u64) {
        match &self.mode {
            Mode::Hidden => {}
            Mode::Bar(bar) => bar.inc(n),
            Mode::Log { every, sink, state } => {
                let mut s = state.lock().unwrap_or_else(|e| e.into_inner());
                s.position += n;
                let now = Instant::now();
                if now.duration_since(s.last) >= *every && s.position < self.total {
                    s.last = now;
                    sink(&self.line(&s, now));
                }
            }
        }
    }

    /// A short status shown after the counts (`added 3  failed 1`).
    pub fn set_message(&self, message: impl Into<String>) {
        match &self.mode {
            Mode::Hidden => {}
            Mode::Bar(bar) => bar.set_message(message.into()),
            Mode::Log { state, .. } => state.lock().unwrap_or_else(|e| e.into_inner()).message = message.into(),
        }
    }

    /// Ends the display: the bar is cleared; in log mode one last line says what was done.
    pub fn finish(&self) {
        match &self.mode {
            Mode::Hidden => {}
            Mode::Bar(bar) => bar.finish_and_clear(),
            Mode::Log { sink, state, .. } => {
                // Nothing done (a cache hit) is nothing to report.
                let s = state.lock().unwrap_or_else(|e| e.into_inner());
                if s.position > 0 {
                    sink(&self.line(&s, Instant::now()));
                }
            }
        }
    }

    /// Wraps a reader so that every byte read counts (for [`Unit::Bytes`]).
    pub fn wrap_read<R: Read>(&self, inner: R) -> ProgressRead<'_, R> {
        ProgressRead { inner, progress: self }
    }

    fn line(&self, s: &LogState, now: Instant) -> String {
        let elapsed = now.duration_since(s.start).as_secs_f64();
        let rate = s.position as f64 / elapsed.max(1e-3);
        let percent = 100.0 * s.position as f64 / self.total.max(1) as f64;
        let eta = if s.position >= self.total || rate <= 0.0 {
            String::new()
        } else {
            format!(", eta {}", HumanDuration(Duration::from_secs_f64((self.total - s.position) as f64 / rate)))
        };
        let counts = match self.unit {
            Unit::Bytes => format!(
                "{} of {} ({percent:.0}%), {}/s",
                HumanBytes(s.position),
                HumanBytes(self.total),
                HumanBytes(rate as u64)
            ),
            Unit::Items(name) => format!("{} of {} {name} ({percent:.0}%), {rate:.1}/s", s.position, self.total),
        };
        let message = if s.message.is_empty() { String::new() } else { format!(", {}", s.message) };
        format!("{}: {counts}{eta}{message}", self.what)
    }
}

impl Drop for Progress {
    fn drop(&mut self) {
        // A bar left behind by an early return (`?`) would stay on screen.
        if let Mode::Bar(bar) = &self.mode
            && !bar.is_finished()
        {
            bar.finish_and_clear();
        }
    }
}

/// A reader that counts what it reads into a [`Progress`].
pub struct ProgressRead<'a, R> {
    inner: R,
    progress: &'a Progress,
}

impl<R: Read> Read for ProgressRead<'_, R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.progress.inc(n as u64);
        Ok(n)
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;

    fn capture(every: Duration, total: u64, unit: Unit) -> (Progress, Arc<Mutex<Vec<String>>>) {
        let lines = Arc::new(Mutex::new(Vec::new()));
        let sink = lines.clone();
        let progress = Progress::logging(
            "downloading w.whl",
            total,
            unit,
            every,
            Box::new(move |l| sink.lock().unwrap().push(l.into())),
        );
        (progress, lines)
    }

    #[test]
    fn a_download_off_a_terminal_logs_bytes_rate_and_eta() {
        let (progress, lines) = capture(Duration::ZERO, 3 << 20, Unit::Bytes);
        let mut out = Vec::new();
        std::io::copy(&mut progress.wrap_read(&[7u8; 1 << 20][..]), &mut out).unwrap();
        progress.finish();
        let lines = lines.lock().unwrap();
        assert!(lines.len() >= 2, "{lines:?}");
        let first = &lines[0];
        assert!(
            first.starts_with("downloading w.whl: ") && first.contains(" of 3.00 MiB (") && first.contains("/s"),
            "{first}"
        );
        assert!(first.contains("eta "), "{first}");
        assert!(lines.last().unwrap().contains("1.00 MiB of 3.00 MiB (33%)"), "{lines:?}");
    }

    #[test]
    fn log_lines_are_spaced_and_a_last_one_says_what_was_done() {
        let (progress, lines) = capture(Duration::from_secs(3600), 10, Unit::Items("panoramas"));
        for _ in 0..10 {
            progress.inc(1);
        }
        progress.set_message("added 9  failed 1");
        assert!(lines.lock().unwrap().is_empty(), "no line before the interval has passed");
        progress.finish();
        let lines = lines.lock().unwrap();
        assert_eq!(lines.len(), 1, "{lines:?}");
        assert!(
            lines[0].contains("10 of 10 panoramas (100%)") && lines[0].ends_with(", added 9  failed 1"),
            "{lines:?}"
        );
        assert!(!lines[0].contains("eta"), "nothing left to wait for: {lines:?}");
    }
}
