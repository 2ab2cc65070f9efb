#!/usr/bin/env bash
# Coverage-guided fuzzing: runs each cargo-fuzz target in fuzz/ (libFuzzer, nightly) for a set time.
#   scripts/cargo_fuzz.sh [SECONDS_PER_TARGET] [TARGET...]    default 300 s, all four targets
# The targets call the entry points that the stable fuzzer (src/fuzz.rs, scripts/fuzz.sh) calls,
# and each corpus (fuzz/corpus/TARGET, not committed) starts from that fuzzer's seeds. A crash, or an
# input slower than 2 s, stops its target and is left in fuzz/artifacts/TARGET/; the script then
# exits 1. Without a nightly toolchain or cargo-fuzz it says so and runs scripts/fuzz.sh instead.
set -uo pipefail
cd "$(dirname "$0")/.."
seconds="${1:-300}"
shift $(( $# > 0 ? 1 : 0 ))
targets=("$@")
[ ${#targets[@]} -gt 0 ] || targets=(image_decode segment_reader graph_reader upload_reader)
# Each target's RSS limit under AddressSanitizer; the readers' own limits keep them far below it.
rss_mb="${PANOLOC_FUZZ_RSS_MB:-4096}"
# The same flags for build and run, so `run` does not rebuild; 16 units build much faster than 1.
flags=(--codegen-units 16)

if ! cargo +nightly --version >/dev/null 2>&1; then
    echo "cargo_fuzz.sh: no nightly toolchain (rustup toolchain install nightly); running the stable fuzzer instead"
    exec scripts/fuzz.sh "$seconds"
fi
if ! cargo +nightly fuzz --version >/dev/null 2>&1; then
    echo "cargo_fuzz.sh: cargo-fuzz is missing (cargo install cargo-fuzz); running the stable fuzzer instead"
    exec scripts/fuzz.sh "$seconds"
fi

# fuzz/ is its own workspace: pin it to the main lock file's versions.
cp Cargo.lock fuzz/Cargo.lock
PANOLOC_FUZZ_CORPUS="$PWD/fuzz/corpus" \
    cargo test -q --lib fuzz::targets::write_seed_corpus -- --exact --ignored >/dev/null ||
    { echo "cargo_fuzz.sh: writing the seed corpus failed"; exit 1; }
cargo +nightly fuzz build "${flags[@]}" || exit 1

mkdir -p target/cargo-fuzz
failed=0
for target in "${targets[@]}"; do
    log="target/cargo-fuzz/$target.log"
    cargo +nightly fuzz run "${flags[@]}" "$target" -- -max_total_time="$seconds" -timeout=2 \
        -rss_limit_mb="$rss_mb" -print_final_stats=1 >"$log" 2>&1
    status=$?
    coverage="$(grep -E '^#[0-9]+[[:space:]]+DONE' "$log" | tail -1 | grep -oE 'cov: [0-9]+ ft: [0-9]+ corp: [^ ]+')"
    execs="$(grep -E '^stat::number_of_executed_units' "$log" | awk '{print $2}')"
    if [ "$status" -eq 0 ]; then
        echo "cargo-fuzz $target: $execs inputs in $seconds s, $coverage, no finding"
    else
        failed=1
        echo "FINDING in $target (exit $status), see $log and fuzz/artifacts/$target/:"
        grep -E 'ERROR: libFuzzer|panicked at|SUMMARY|Test unit written' "$log" | head -5
    fi
done
exit "$failed"
