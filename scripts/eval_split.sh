#!/usr/bin/env bash
# Builds the evaluation set of docs/RESULTS.md from ../shared/data (never copied into the repo):
# the first 200 even-numbered (evaluation split) panoramas, 2 synthetic queries each (seed 1),
# then indexes them with the given window/encoder flags and prints the evaluation as JSON.
#
#   scripts/eval_split.sh OUT_DIR [panoloc index flags...]
#   scripts/eval_split.sh /tmp/ev --fov 60 --window-count 16
set -euo pipefail
out=${1:?usage: scripts/eval_split.sh OUT_DIR [index flags...]}
shift
data=${PANOLOC_SHARED_DATA:-$(cd "$(dirname "$0")/../.." && pwd)/shared/data/gallery}
bin=${PANOLOC_BIN:-$(dirname "$0")/../target/release/panoloc}
mkdir -p "$out"
if [ ! -f "$out/manifest.csv" ]; then
    python3 - "$data" "$out/manifest.csv" <<'PY'
import csv, sys
data, dest = sys.argv[1], sys.argv[2]
rows = [r for r in csv.DictReader(open(f"{data}/gallery.csv")) if int(r["id"].split("_")[1]) % 2 == 0][:200]
with open(dest, "w", newline="") as f:
    w = csv.writer(f)
    w.writerow(["file", "lat", "lon", "heading_deg", "captured_at", "external_id"])
    for r in rows:
        w.writerow([f"{data}/{r['file']}", r["lat"], r["lon"], r["heading_deg"], r["capture_date"], r["id"]])
PY
fi
[ -f "$out/q/queries.csv" ] || "$bin" make-queries --panoramas "$out/manifest.csv" --out "$out/q" --seed 1 --per-panorama 2
name=$(echo "g $*" | tr -c 'a-zA-Z0-9\n' '_')
rm -rf "${out:?}/$name"
"$bin" index --gallery "$out/$name" "$out/manifest.csv" "$@" >&2
"$bin" eval --gallery "$out/$name" --queries "$out/q/queries.csv" --json
