#!/usr/bin/env bash
# Re-ranking by local matches (issue 13) on a dev split made by scripts/dev_protocols.sh.
#
#   scripts/rerank_sweep.sh SET_DIR GALLERY OUT_DIR [KMAX]
#   scripts/rerank_sweep.sh /tmp/dev13/odd /tmp/rr/g /tmp/rr/sweep 100
#
# GALLERY must hold local features (`panoloc index --local-features`, or `panoloc gallery
# local-features` on a copy of a gallery indexed without). For each protocol it runs `panoloc
# eval --rerank KMAX` once, keeping every query's KMAX answers with their cosine and verified
# inliers, then replays the re-ranking for each K <= KMAX and weight from those predictions (the
# same order `--rerank K --rerank-weight W` gives: the top K by cosine re-sorted by cosine + W *
# inliers / patches, the rest after them). It then times `panoloc localize --json` (p50 of
# `timing_ms`) over the first LOCALIZE_N (default 30) hard queries for a few K.
# Tune on the odd (training) split only.
set -euo pipefail
set_dir=${1:?usage: scripts/rerank_sweep.sh SET_DIR GALLERY OUT_DIR [KMAX]}
gallery=${2:?gallery}
out=${3:?out dir}
kmax=${4:-100}
bin=${PANOLOC_BIN:-$(dirname "$0")/../target/release/panoloc}
n_localize=${LOCALIZE_N:-30}
mkdir -p "$out"
for protocol in synthetic hard neighbour; do
    if [ ! -f "$out/$protocol.jsonl" ]; then
        "$bin" eval --gallery "$gallery" --queries "$set_dir/q_$protocol/queries.csv" --rerank "$kmax" --json \
            --predictions "$out/$protocol.part.jsonl" > "$out/$protocol.summary.json"
        mv "$out/$protocol.part.jsonl" "$out/$protocol.jsonl"
    fi
done
python3 - "$out" <<'PY'
import json, sys
out = sys.argv[1]
patches = 256
ks = [0, 10, 20, 30, 50, 100]
weights = [0.5, 1.0, 1.5, 2.0, 3.0, 1e6]
def recall(rows, k, w):
    hits = {1: 0, 5: 0, 10: 0}
    for answers in rows:
        glob = sorted(answers, key=lambda a: (-a["score"], a["panorama_id"]))
        top = sorted(glob[:k], key=lambda a: -(a["score"] + w * (a["inliers"] or 0) / patches))
        ranked = top + glob[k:]
        first = next((i for i, a in enumerate(ranked) if a["positive"]), None)
        for n in hits:
            hits[n] += first is not None and first < n
    return [100.0 * hits[n] / len(rows) for n in (1, 5, 10)]
data = {}
for p in ("synthetic", "hard", "neighbour"):
    data[p] = [json.loads(l)["answers"] for l in open(f"{out}/{p}.jsonl")]
    s = json.load(open(f"{out}/{p}.summary.json"))
    print(f"# {p}: {s['queries']} queries, R@1/5/10 {[s['recall'][k] for k in ('r@1', 'r@5', 'r@10')]}, ms per query {s['ms_per_query']}")
print("| K | weight | synthetic R@1 / 5 / 10 | hard R@1 / 5 / 10 | neighbour R@1 / 5 / 10 |")
print("|---|---|---|---|---|")
for k in ks:
    for w in (weights if k else [0.0]):
        cells = [" / ".join("%.1f" % r for r in recall(data[p], k, w)) for p in ("synthetic", "hard", "neighbour")]
        print(f"| {k} | {'inliers only' if w >= 1e6 else w} | " + " | ".join(cells) + " |")
PY
# localize p50 over the first hard queries, K = 0 (off) and a few K
files=$(python3 -c 'import csv, os, sys
rows = list(csv.DictReader(open(sys.argv[1])))[: int(sys.argv[2])]
base = os.path.dirname(sys.argv[1])
print(" ".join(os.path.join(base, r["file"]) for r in rows))' "$set_dir/q_hard/queries.csv" "$n_localize")
for k in 0 20 50 100; do
    # shellcheck disable=SC2086
    "$bin" localize --gallery "$gallery" --json --rerank "$k" $files > "$out/localize_k$k.json"
    python3 - "$out/localize_k$k.json" "$k" <<'PY'
import json, statistics, sys
answers = json.load(open(sys.argv[1]))
t = {key: statistics.median(a["timing_ms"][key] for a in answers) for key in ("decode", "encode", "search", "rerank", "total")}
print(f"localize --rerank {sys.argv[2]}: p50 over {len(answers)} hard queries, ms: " + ", ".join(f"{k} {v:.1f}" for k, v in t.items()))
PY
done
