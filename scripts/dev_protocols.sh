#!/usr/bin/env bash
# The dev protocols of issue 13 on one split of ../shared/data (never copied into the repo): builds
# the split's manifest from gallery.csv, renders the query sets of the three protocols of
# `panoloc make-queries` once, indexes the split with the given flags, and prints `panoloc eval
# --json` for each protocol, then a one-line table of R@1/5/10.
#
#   scripts/dev_protocols.sh OUT_DIR [--split odd|even] [--limit N] [index flags...]
#   scripts/dev_protocols.sh /tmp/dev                                  # odd split, today's default
#   scripts/dev_protocols.sh /tmp/dev --model dinov2-s14 --block 8 --aggregator cls+gem
#
# Tune on the odd (training) split only; the even split is for the final report, once.
# - synthetic: 2 per panorama, seed 1 (the protocol of ../shared/data/README.md);
# - hard: 2 per panorama, seed 2;
# - neighbour: NEIGHBOUR_PER (default 8) per panorama that has another within 25 m, seed 3. The odd
#   split has only 8 such panoramas, so 2 each would give 16 queries, 6 points of recall apiece.
# Query sets and galleries are kept in OUT_DIR and reused: a second configuration re-renders
# nothing, and a gallery is rebuilt only if its indexing did not finish.
set -euo pipefail
out=${1:?usage: scripts/dev_protocols.sh OUT_DIR [--split odd|even] [--limit N] [index flags...]}
shift
split=odd
limit=
while [ $# -gt 0 ]; do
    case "$1" in
        --split) split=${2:?--split odd|even}; shift 2 ;;
        --limit) limit=${2:?--limit N}; shift 2 ;;
        *) break ;;
    esac
done
case "$split" in odd | even) ;; *) echo "--split must be odd or even" >&2; exit 2 ;; esac
data=${PANOLOC_SHARED_DATA:-$(cd "$(dirname "$0")/../.." && pwd)/shared/data/gallery}
bin=${PANOLOC_BIN:-$(dirname "$0")/../target/release/panoloc}
per_neighbour=${NEIGHBOUR_PER:-8}
set_dir="$out/$split${limit:+_first$limit}"
mkdir -p "$set_dir"
if [ ! -f "$set_dir/manifest.csv" ]; then
    python3 - "$data" "$set_dir/manifest.csv" "$split" "${limit:-0}" <<'PY'
import csv, sys
data, dest, split, limit = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
parity = 1 if split == "odd" else 0
rows = [r for r in csv.DictReader(open(f"{data}/gallery.csv")) if int(r["id"].split("_")[1]) % 2 == parity]
if limit:
    rows = rows[:limit]
with open(dest + ".part", "w", newline="") as f:
    w = csv.writer(f)
    w.writerow(["file", "lat", "lon", "heading_deg", "captured_at", "external_id"])
    for r in rows:
        w.writerow([f"{data}/{r['file']}", r["lat"], r["lon"], r["heading_deg"], r["capture_date"], r["id"]])
import os
os.replace(dest + ".part", dest)
PY
fi
render() { # protocol seed per-panorama
    local q="$set_dir/q_$1"
    if [ ! -f "$q/.done" ]; then
        rm -rf "$q"
        "$bin" make-queries --protocol "$1" --seed "$2" --per-panorama "$3" --panoramas "$set_dir/manifest.csv" --out "$q" >&2
        touch "$q/.done"
    fi
}
render synthetic 1 2
render hard 2 2
render neighbour 3 "$per_neighbour"
name=$(echo "g $*" | tr -c 'a-zA-Z0-9\n' '_')
gallery="$set_dir/$name"
if [ ! -f "$gallery.done" ]; then
    rm -rf "$gallery"
    start=$(date +%s)
    "$bin" index --gallery "$gallery" "$set_dir/manifest.csv" "$@" >&2
    echo "$(( $(date +%s) - start ))" > "$gallery.done"
fi
# DEV_INDEX_ONLY=1: render and index, no eval (scripts/window_banks.sh evaluates with --predictions).
[ -z "${DEV_INDEX_ONLY:-}" ] || exit 0
table=""
for protocol in synthetic hard neighbour; do
    result=$("$bin" eval --gallery "$gallery" --queries "$set_dir/q_$protocol/queries.csv" --json)
    echo "$result"
    table+=$(python3 -c 'import json, sys
s = json.loads(sys.argv[1])
r = [s["recall"][k] for k in ("r@1", "r@5", "r@10")]
print("%s: %d queries, R@1 %.2f, R@5 %.2f, R@10 %.2f; " % (sys.argv[2], s["queries"], *r), end="")' "$result" "$protocol")
done
echo "# $split split, index flags: ${*:-(defaults)}, indexed in $(cat "$gallery.done") s: $table" >&2
