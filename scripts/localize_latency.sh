#!/usr/bin/env bash
# Localize latency end to end (decode, encode, search, re-rank), as `localize --json` times each
# photo in one process (the model loaded once), with re-ranking off and at the default K = 20.
#
#   scripts/localize_latency.sh GALLERY QUERIES_CSV [N]      # the first N photos (default 40)
#
# Prints p50 / p90 of each part and of the total, in ms. Run it on a quiet machine: the figures
# are wall-clock on whatever else runs.
set -euo pipefail
gallery=${1:?usage: scripts/localize_latency.sh GALLERY QUERIES_CSV [N]}
queries=${2:?usage: scripts/localize_latency.sh GALLERY QUERIES_CSV [N]}
n=${3:-40}
bin=${PANOLOC_BIN:-$(dirname "$0")/../target/release/panoloc}
mapfile -t photos < <(python3 - "$queries" "$n" <<'PY'
import csv, os, sys
path, n = sys.argv[1], int(sys.argv[2])
rows = list(csv.DictReader(open(path)))[:n]
for r in rows:
    print(os.path.join(os.path.dirname(path), r["file"]))
PY
)
for k in 0 20; do
    "$bin" localize --gallery "$gallery" --rerank "$k" --json "${photos[@]}" |
        python3 -c 'import json, sys
answers = json.load(sys.stdin)
def q(values, p):
    values = sorted(values)
    return values[min(len(values) - 1, int(p * len(values)))]
parts = ("decode", "encode", "search", "rerank", "total")
cells = []
for part in parts:
    values = [a["timing_ms"][part] for a in answers]
    cells.append("%s %.1f / %.1f" % (part, q(values, 0.5), q(values, 0.9)))
print("rerank K=%s, %d photos, p50 / p90 ms: %s" % (sys.argv[1], len(answers), ", ".join(cells)))' "$k"
done
