#!/usr/bin/env bash
# The window/encoder ablation of docs/RESULTS.md (PanoVPR's Table 2, on ../shared/data).
# Every row is one gallery built by scripts/eval_split.sh over the same evaluation set (the first
# 200 even-numbered panoramas, 2 make-queries photos each, seed 1) and evaluated with `panoloc eval`.
#
#   scripts/ablation.sh OUT_DIR [ROW...]     run the rows (all by default), most informative first
#   scripts/ablation.sh OUT_DIR --table      print the Markdown table of the rows that finished
#   scripts/ablation.sh --list               print the rows and their index flags
#
# A row whose OUT_DIR/results/ROW.json exists is skipped, so an interrupted run resumes. Logs go to
# OUT_DIR/logs/ROW.log. CPU-bound: run it with `nice -n 10` on a shared machine.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)

# name|index flags. The order is the run order, most informative first: the paper's window
# comparison on the fast CNN (a DINOv2 gallery costs ~6x a MobileNetV2 one), then the DINOv2
# readouts, then the rest of the grid. Shared maps apply to band windows of CNNs only.
rows=(
    "mnv2-gnomonic60-n16-gap|"
    "mnv2-resize-gap|--windows resize"
    "mnv2-strip-n16-gap|--windows strip --window-count 16"
    "mnv2-band-n16-gap|--windows band --window-count 16"
    "mnv2-strip-n8-gap|--windows strip --window-count 8"
    "mnv2-strip-n32-gap|--windows strip --window-count 32"
    "mnv2-strip-n16-nocyclic-gap|--windows strip --window-count 16 --no-cyclic"
    "mnv2-gnomonic60-n16-gem|--aggregator gem"
    "mnv2-band-n16-gap-shared|--windows band --window-count 16 --shared-map"
    "dinov2-b8-gem-gnomonic60-n16|--model dinov2-s14 --block 8 --aggregator gem"
    "dinov2-final-cls-gnomonic60-n16|--model dinov2-s14 --block final --aggregator cls"
    "mnv2-strip-n24-gap|--windows strip --window-count 24"
    "mnv2-band-n24-gap|--windows band --window-count 24"
    "dinov2-final-gem-gnomonic60-n16|--model dinov2-s14 --block final --aggregator gem"
    "dinov2-b8-clsgem-gnomonic60-n16|--model dinov2-s14 --block 8 --aggregator cls+gem"
    "dinov2-final-clsgem-gnomonic60-n16|--model dinov2-s14 --block final --aggregator cls+gem"
    "dinov2-b7-gem-gnomonic60-n16|--model dinov2-s14 --block 7 --aggregator gem"
    "dinov2-b9-gem-gnomonic60-n16|--model dinov2-s14 --block 9 --aggregator gem"
    "dinov2-b6-gem-gnomonic60-n16|--model dinov2-s14 --block 6 --aggregator gem"
    "dinov2-b8-cls-gnomonic60-n16|--model dinov2-s14 --block 8 --aggregator cls"
    "mnv2-band-n16-gem|--windows band --window-count 16 --aggregator gem"
    "mnv2-band-n16-gem-shared|--windows band --window-count 16 --aggregator gem --shared-map"
    "mnv2-band-n24-gap-shared|--windows band --window-count 24 --shared-map"
    "dinov2-b7-clsgem-gnomonic60-n16|--model dinov2-s14 --block 7 --aggregator cls+gem"
    "dinov2-b9-clsgem-gnomonic60-n16|--model dinov2-s14 --block 9 --aggregator cls+gem"
    "dinov2-b6-clsgem-gnomonic60-n16|--model dinov2-s14 --block 6 --aggregator cls+gem"
    "dinov2-b7-cls-gnomonic60-n16|--model dinov2-s14 --block 7 --aggregator cls"
    "dinov2-b9-cls-gnomonic60-n16|--model dinov2-s14 --block 9 --aggregator cls"
    "dinov2-b6-cls-gnomonic60-n16|--model dinov2-s14 --block 6 --aggregator cls"
    "dinov2-b8-gem-band-n16|--model dinov2-s14 --block 8 --aggregator gem --windows band --window-count 16"
    "dinov2-b8-gem-strip-n16|--model dinov2-s14 --block 8 --aggregator gem --windows strip --window-count 16"
)

flags_of() {
    local r
    for r in "${rows[@]}"; do
        [ "${r%%|*}" = "$1" ] && { echo "${r#*|}"; return 0; }
    done
    echo "unknown row: $1" >&2
    return 1
}

if [ "${1:-}" = "--list" ]; then
    for r in "${rows[@]}"; do printf '%-38s %s\n' "${r%%|*}" "${r#*|}"; done
    exit 0
fi
out=${1:?usage: scripts/ablation.sh OUT_DIR [ROW...|--table]}
shift

if [ "${1:-}" = "--table" ]; then
    names=()
    for r in "${rows[@]}"; do names+=("${r%%|*}|${r#*|}"); done
    python3 - "$out" "${names[@]}" <<'PY'
import json, os, re, sys
out, rows = sys.argv[1], [r.split("|", 1) for r in sys.argv[2:]]
print("| row | index flags | encoder | windows | R@1 | R@5 | R@10 | R@20 | yaw median / p90 | encode ms/query* | index panoramas/min* |")
print("|---|---|---|---|---|---|---|---|---|---|---|")
missing = []
for name, flags in rows:
    path = f"{out}/results/{name}.json"
    if not os.path.exists(path):
        missing.append(name)
        continue
    r = json.load(open(path))
    rec = r["recall"]
    w = r["windows"]
    k = w["kind"]
    kind = k["kind"] + (f" {k['fov_deg']:g}°" if "fov_deg" in k else "")
    kind += f", N = {w['count']}" + ("" if w["cyclic"] else ", not cyclic")
    if "shared-map" in flags:
        kind += ", shared map"
    y = r["yaw_error_deg"]
    yaw = f"{y['median']:.1f}° / {y['p90']:.1f}°" if y["median"] is not None else "-"
    speed = "-"
    log = f"{out}/logs/{name}.log"
    if os.path.exists(log):
        m = re.search(r"\(([0-9.]+) panoramas/min\)", open(log).read())
        speed = m.group(1) if m else "-"
    print(f"| {name} | `{flags or '(defaults)'}` | `{r['encoder']}` | {kind} | {rec['r@1']:.2f} | {rec['r@5']:.2f} | "
          f"{rec['r@10']:.2f} | {rec['r@20']:.2f} | {yaw} | {r['ms_per_query']['encode']:.1f} | {speed} |")
print("\n\\* Wall-clock on a shared 2-core machine while other jobs ran: contaminated, not benchmarks.")
if missing:
    print("\nNot run (no result): " + ", ".join(missing))
PY
    exit 0
fi

mkdir -p "$out/results" "$out/logs"
if [ $# -eq 0 ]; then
    set -- $(for r in "${rows[@]}"; do echo "${r%%|*}"; done)
fi
for name in "$@"; do
    flags=$(flags_of "$name")
    result="$out/results/$name.json"
    if [ -f "$result" ]; then
        echo "$name: done already" >&2
        continue
    fi
    echo "$(date -u +%H:%M:%S) $name: scripts/eval_split.sh $out $flags" >&2
    # shellcheck disable=SC2086 # the flags are words on purpose
    if "$here/eval_split.sh" "$out" $flags >"$result.part" 2>"$out/logs/$name.log"; then
        mv "$result.part" "$result"
        echo "$(date -u +%H:%M:%S) $name: $(python3 -c 'import json,sys; r=json.load(open(sys.argv[1]))["recall"]; print(" ".join(f"{k} {v:.2f}" for k,v in r.items()))' "$result")" >&2
    else
        echo "$(date -u +%H:%M:%S) $name: FAILED (see $out/logs/$name.log)" >&2
        rm -f "$result.part"
    fi
done
