#!/usr/bin/env bash
# Fits the confidence calibration on the TRAINING (odd-numbered) split of ../shared/data, never the
# evaluation split: 200 odd panoramas are indexed with the default settings, and 2 synthetic queries
# (seed 2) and 2 `hard` ones (seed 4: other lenses, tilt, colour, blur, occluders, closer to phone
# photos) are made from each of the 225 odd panoramas, so 100 queries come from places the gallery
# lacks and wrong answers are well represented. Prints `panoloc calibrate` JSON.
#
#   scripts/calibrate.sh OUT_DIR [index flags...]     # e.g. --model mobilenetv2 for its built-in fit
# Then check the fit on the evaluation split (a gallery and queries from scripts/eval_split.sh):
#   panoloc calibrate --gallery EVAL_GALLERY --queries EVAL_QUERIES.csv --check
set -euo pipefail
out=${1:?usage: scripts/calibrate.sh OUT_DIR [index flags...]}
shift
data=${PANOLOC_SHARED_DATA:-$(cd "$(dirname "$0")/../.." && pwd)/shared/data/gallery}
bin=${PANOLOC_BIN:-$(dirname "$0")/../target/release/panoloc}
mkdir -p "$out"
python3 - "$data" "$out" <<'PY'
import csv, sys
data, out = sys.argv[1], sys.argv[2]
rows = [r for r in csv.DictReader(open(f"{data}/gallery.csv")) if int(r["id"].split("_")[1]) % 2 == 1]
for name, subset in [("gallery.csv", rows[:200]), ("queried.csv", rows[:250])]:
    with open(f"{out}/{name}", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["file", "lat", "lon", "heading_deg", "captured_at", "external_id"])
        for r in subset:
            w.writerow([f"{data}/{r['file']}", r["lat"], r["lon"], r["heading_deg"], r["capture_date"], r["id"]])
PY
[ -f "$out/q/queries.csv" ] || "$bin" make-queries --panoramas "$out/queried.csv" --out "$out/q" --seed 2 --per-panorama 2 >&2
[ -f "$out/qh/queries.csv" ] || "$bin" make-queries --protocol hard --panoramas "$out/queried.csv" --out "$out/qh" --seed 4 --per-panorama 2 >&2
# One query list over both sets (files by absolute path).
python3 - "$out" <<'PY'
import csv, os, sys
out = sys.argv[1]
with open(f"{out}/all.csv.part", "w", newline="") as f:
    w = csv.writer(f)
    w.writerow(["file", "external_id", "lat", "lon"])
    for q in ("q", "qh"):
        for r in csv.DictReader(open(f"{out}/{q}/queries.csv")):
            w.writerow([os.path.abspath(f"{out}/{q}/{r['file']}"), r["external_id"], r["lat"], r["lon"]])
os.replace(f"{out}/all.csv.part", f"{out}/all.csv")
PY
[ -f "$out/gallery.done" ] || { rm -rf "$out/gallery"; "$bin" index --gallery "$out/gallery" "$out/gallery.csv" "$@" >&2; touch "$out/gallery.done"; }
"$bin" calibrate --gallery "$out/gallery" --queries "$out/all.csv"
