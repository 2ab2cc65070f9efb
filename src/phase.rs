//! A debug hook for fault tests: with `PANOLOC_TRACE_PHASES=1`, each step of a write announces
//! itself on stderr (`panoloc-phase NAME`, unbuffered) as it begins, so a test that kills the
//! process can tell where the kill fell. Off, it costs one relaxed load.

use std::sync::OnceLock;

/// Announces that the write step `name` begins.
pub fn mark(name: &str) {
    static ON: OnceLock<bool> = OnceLock::new();
    if *ON.get_or_init(|| std::env::var_os("PANOLOC_TRACE_PHASES").is_some_and(|v| v == "1")) {
        eprintln!("panoloc-phase {name}");
    }
}
