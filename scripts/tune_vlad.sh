#!/usr/bin/env bash
# The VLAD tuning sweep of docs/RESULTS.md ("VLAD (issue 13)"), on the TRAINING (odd) split only:
# never point it at the even split, which is kept for the final report.
#
#   scripts/tune_vlad.sh OUT_DIR [ROW...]   build and evaluate the rows (all by default)
#   scripts/tune_vlad.sh OUT_DIR --table    print the Markdown table of the rows that finished
#   scripts/tune_vlad.sh --list             print the rows and their encoder flags
#
# From ../shared/data/gallery (never copied into the repo) it writes OUT_DIR/tune.csv (the first 100
# odd-numbered panoramas: the tuning gallery and its queries) and OUT_DIR/fit.csv (the last 50 odd
# ones, disjoint from tune.csv: what vocabularies and whitenings are fitted on). Every row indexes
# tune.csv with gnomonic 60° N = 16 windows (one bank) and is evaluated on each query set that exists:
# OUT_DIR/q (synthetic, `make-queries --seed 1 --per-panorama 2`, always made) and OUT_DIR/q-hard,
# OUT_DIR/q-neighbour (made when `make-queries --protocol` exists; 8 views per eligible panorama).
# Vocabularies (OUT_DIR/vocab) and whitenings (OUT_DIR/pca) are fitted when missing. A finished
# result is skipped, so a run resumes.
# CPU-bound: run it under `nice -n 10` on a shared machine.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
data=${PANOLOC_SHARED_DATA:-$(cd "$here/../.." && pwd)/shared/data/gallery}
bin=${PANOLOC_BIN:-$here/../target/release/panoloc}
# name|encoder flags. @VOCAB(block,facet) and @PCA(block,facet,dims,power) are replaced by a fitted
# file's flags.
rows=(
    "mnv2-gap|"
    "dinov2-b8-clsgem|--model dinov2-s14 --block 8 --aggregator cls+gem"
    "vlad32-b8-value|@VOCAB(8,value)"
    "vlad32-b7-value|@VOCAB(7,value)"
    "vlad32-b9-value|@VOCAB(9,value)"
    "vlad32-b6-value|@VOCAB(6,value)"
    "vlad32-b8-token|@VOCAB(8,token)"
    "vlad32-b7-token|@VOCAB(7,token)"
    "vlad32-b9-token|@VOCAB(9,token)"
    "vlad32-b6-token|@VOCAB(6,token)"
    "vlad32-b8-value-pca512|@PCA(8,value,512,1)"
    "vlad32-b7-value-pca512|@PCA(7,value,512,1)"
    "vlad32-b8-value-pca512-nowhite|@PCA(8,value,512,0)"
    "vlad32-b7-value-pca384|@PCA(7,value,384,1)"
    "vlad32-b7-value-pca384-p05|@PCA(7,value,384,0.5)"
    "vlad32-b7-value-reduce384|--model dinov2-s14 --block 7 --facet value --reduce 384 --reduce-sample 1600"
    "vlad32-b7-value-reduce384-p05|--model dinov2-s14 --block 7 --facet value --reduce 384 --reduce-sample 1600 --reduce-power 0.5"
    "vlad32-b7-value-reduce384-p025|--model dinov2-s14 --block 7 --facet value --reduce 384 --reduce-sample 1600 --reduce-power 0.25"
    "vlad32-b7-value-reduce384-p05-s1024|--model dinov2-s14 --block 7 --facet value --reduce 384 --reduce-power 0.5"
)
if [ "${1:-}" = "--list" ]; then
    for r in "${rows[@]}"; do printf '%-32s %s\n' "${r%%|*}" "${r#*|}"; done
    exit 0
fi
out=${1:?usage: scripts/tune_vlad.sh OUT_DIR [ROW...] | --table | --list}
shift
mkdir -p "$out/results" "$out/logs" "$out/vocab" "$out/pca"

if [ "${1:-}" = "--table" ]; then
    python3 - "$out" "${rows[@]}" <<'PY'
import json, os, re, sys
out, rows = sys.argv[1], sys.argv[2:]
sets = [s for s in ("synthetic", "hard", "neighbour") if any(os.path.exists(f"{out}/results/{r.split('|')[0]}.{s}.json") for r in rows)]
head = " | ".join(f"{s} R@1 / 5 / 10" for s in sets)
print(f"| row | encoder | dim | {head} | encode ms/query* | index panoramas/min* | segment bytes/window | all bytes/window |")
print("|---|---|---|" + "---|" * len(sets) + "---|---|---|---|")
for r in rows:
    name = r.split("|")[0]
    res = {s: f"{out}/results/{name}.{s}.json" for s in sets}
    if not any(os.path.exists(p) for p in res.values()):
        continue
    cells, enc, ms = [], "", ""
    for s in sets:
        if os.path.exists(res[s]):
            j = json.load(open(res[s]))
            rec = j["recall"]
            enc = j["encoder"]
            cells.append(f"{rec['r@1']:.1f} / {rec['r@5']:.1f} / {rec['r@10']:.1f}")
            if s == "synthetic" or not ms:
                ms = f"{j['ms_per_query']['encode']:.0f}"
        else:
            cells.append("-")
    log = open(f"{out}/logs/{name}.index.log").read() if os.path.exists(f"{out}/logs/{name}.index.log") else ""
    m = re.search(r"\(([0-9.]+) panoramas/min\)", log)
    speed = m.group(1) if m else "-"
    stats = f"{out}/results/{name}.stats.json"
    dim = seg = bpw = "-"
    if os.path.exists(stats):
        st = json.load(open(stats))
        seg = st["bytes"]["segments"] / st["windows"]
        dim = f"{round(seg / 4 / 1024) * 1024 if seg > 8192 else round(seg / 4)}"
        seg = f"{seg:,.0f}"
        bpw = f"{st['bytes_per_window']:,.0f}"
    print(f"| {name} | `{enc}` | {dim} | " + " | ".join(cells) + f" | {ms} | {speed} | {seg} | {bpw} |")
print("\n\\* Wall-clock on a shared 2-core machine while other jobs ran: indicative, not benchmarks.")
PY
    exit 0
fi

if [ ! -f "$out/tune.csv" ]; then
    python3 - "$data" "$out" <<'PY'
import csv, sys
data, out = sys.argv[1], sys.argv[2]
odd = [r for r in csv.DictReader(open(f"{data}/gallery.csv")) if int(r["id"].split("_")[1]) % 2 == 1]
def write(dest, rows):
    with open(dest, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["file", "lat", "lon", "heading_deg", "captured_at", "external_id"])
        for r in rows:
            w.writerow([f"{data}/{r['file']}", r["lat"], r["lon"], r["heading_deg"], r["capture_date"], r["id"]])
write(f"{out}/fit.csv", odd[-50:])
write(f"{out}/tune.csv", odd[:100])
PY
fi
[ -f "$out/q/queries.csv" ] || "$bin" make-queries --panoramas "$out/tune.csv" --out "$out/q" --seed 1 --per-panorama 2
for protocol in hard neighbour; do
    if [ ! -f "$out/q-$protocol/queries.csv" ] && "$bin" make-queries --help | grep -q -- "--protocol"; then
        # Only 8 of the 100 tuning panoramas have another within 25 m: 8 views each for neighbour.
        per=2
        [ "$protocol" = neighbour ] && per=8
        "$bin" make-queries --panoramas "$out/tune.csv" --out "$out/q-$protocol" --seed 1 --per-panorama "$per" \
            --protocol "$protocol" >"$out/logs/make-queries-$protocol.log" 2>&1 || echo "make-queries $protocol failed" >&2
    fi
done

vocab_flags() { # block facet
    local file="$out/vocab/b$1-$2-k32.safetensors"
    local shipped="$here/../src/encoder/vocab/dinov2-s14-b$1v-k32.safetensors"
    # The shipped vocabularies are the pin (a refit on another CPU may differ in its last bits).
    if [ ! -f "$file" ] && [ "$2" = value ] && [ -f "$shipped" ]; then
        cp "$shipped" "$file"
    fi
    if [ ! -f "$file" ]; then
        "$bin" vocab fit --panoramas "$out/fit.csv" --model dinov2-s14 --block "$1" --facet "$2" -k 32 \
            --out "$file" >"$out/logs/vocab-b$1-$2.log" 2>&1
    fi
    echo "--model dinov2-s14 --block $1 --facet $2 --aggregator vlad32 --vocab $file"
}
pca_flags() { # block facet dims power
    local base file
    base=$(vocab_flags "$1" "$2")
    file="$out/pca/b$1-$2-k32-pca$3-p$4.safetensors"
    if [ ! -f "$file" ]; then
        # shellcheck disable=SC2086
        "$bin" vocab whiten --panoramas "$out/fit.csv" $base --fov 60 --window-count 16 --banks none \
            --dims "$3" --power "$4" --out "$file" \
            >"$out/logs/pca-b$1-$2-$3-$4.log" 2>&1
    fi
    echo "$base --whiten $file"
}
flags_of() {
    local r spec
    for r in "${rows[@]}"; do
        [ "${r%%|*}" = "$1" ] || continue
        spec=${r#*|}
        case "$spec" in
            @VOCAB*) spec=${spec#@VOCAB(}; spec=${spec%)}; vocab_flags ${spec//,/ } ;;
            @PCA*) spec=${spec#@PCA(}; spec=${spec%)}; pca_flags ${spec//,/ } ;;
            *) echo "$spec" ;;
        esac
        return 0
    done
    echo "unknown row: $1" >&2
    return 1
}

if [ $# -eq 0 ]; then
    set -- $(for r in "${rows[@]}"; do echo "${r%%|*}"; done)
fi
for name in "$@"; do
    flags=$(flags_of "$name") || { echo "$name: fitting failed (see $out/logs)" >&2; continue; }
    gallery="$out/g-$name"
    if [ ! -f "$out/results/$name.stats.json" ]; then
        echo "$(date -u +%H:%M:%S) $name: index $flags" >&2
        rm -rf "$gallery"
        # shellcheck disable=SC2086 # the flags are words on purpose
        if ! "$bin" index --gallery "$gallery" "$out/tune.csv" --fov 60 --window-count 16 --banks none $flags \
            >"$out/logs/$name.index.log" 2>&1; then
            echo "$name: index FAILED (see $out/logs/$name.index.log)" >&2
            continue
        fi
        "$bin" gallery stats --gallery "$gallery" >"$out/results/$name.stats.json"
    fi
    for set in synthetic hard neighbour; do
        queries="$out/q/queries.csv"
        [ "$set" = synthetic ] || queries="$out/q-$set/queries.csv"
        result="$out/results/$name.$set.json"
        [ -f "$queries" ] && [ ! -f "$result" ] || continue
        if "$bin" eval --gallery "$gallery" --queries "$queries" --json >"$result.part" 2>"$out/logs/$name.$set.log"; then
            mv "$result.part" "$result"
            echo "$(date -u +%H:%M:%S) $name $set: $(python3 -c 'import json,sys; r=json.load(open(sys.argv[1]))["recall"]; print(" ".join(f"{k} {v:.2f}" for k,v in r.items()))' "$result")" >&2
        else
            echo "$name $set: eval FAILED (see $out/logs/$name.$set.log)" >&2
            rm -f "$result.part"
        fi
    done
done
