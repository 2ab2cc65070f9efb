//! A debug hook for fault tests: with `PANOLOC_TRACE_PHASES=1`, each step of a write announces
//! itself on stderr (`panoloc-phase NAME`, unbuffered) as it begins, so a test that kills the
//! process can tell where the kill fell. With `PANOLOC_STOP_AT_PHASE=NAME` as well, the process
//! stops itself (SIGSTOP) as step NAME begins, so a test can kill it exactly there. Off, it costs
//! one relaxed load.

use std::sync::OnceLock;

/// Announces that the write step `name` begins.
pub fn mark(name: &str) {
    static ON: OnceLock<Option<Option<String>>> = OnceLock::new();
    let on = ON.get_or_init(|| {
        std::env::var_os("PANOLOC_TRACE_PHASES")
            .is_some_and(|v| v == "1")
            .then(|| std::env::var("PANOLOC_STOP_AT_PHASE").ok())
    });
    if let Some(stop_at) = on {
        eprintln!("panoloc-phase {name}");
        if stop_at.as_deref() == Some(name) {
            // SAFETY: raise has no memory-safety preconditions.
            unsafe { libc::raise(libc::SIGSTOP) };
        }
    }
}
