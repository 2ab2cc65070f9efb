#!/usr/bin/env bash
# Runs each fuzz target (src/fuzz.rs: a seeded mutation fuzzer on stable Rust) for a set time.
#   scripts/fuzz.sh [SECONDS_PER_TARGET]     default 60; PANOLOC_FUZZ_SEED=N replays a run
# A finding fails its target and leaves the input in target/fuzz-findings/.
# The same targets, coverage-guided with cargo-fuzz (nightly): scripts/cargo_fuzz.sh.
set -uo pipefail
cd "$(dirname "$0")/.."
export PANOLOC_FUZZ_SECONDS="${1:-60}"
log="$(mktemp)"
trap 'rm -f "$log"' EXIT
cargo test -q --lib --no-run
failed=0
for target in fuzz_image_decoding_with_limits fuzz_segment_reader fuzz_graph_reader_at_start_up \
    fuzz_the_graph_parser_unverified fuzz_the_upload_reader; do
    if cargo test -q --lib "fuzz::targets::$target" -- --exact --nocapture >"$log" 2>&1; then
        grep -E '^fuzz ' "$log"
    else
        failed=1
        echo "FINDING in $target:"
        grep -E '^fuzz |panicked' "$log"
    fi
done
exit "$failed"
