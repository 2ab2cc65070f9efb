#!/usr/bin/env bash
# A fused descriptor (issue 13), measured by replay on the odd (training) split: DINOv2 VLAD (the
# default encoder: block 7 value facet) fused with MobileNetV2 GAP over the same panoramas. Each
# gallery is evaluated search-only (exact, every panorama's score kept) on the dev protocols' query
# sets of scripts/dev_protocols.sh with `eval --predictions`; scripts/fused.py then ranks by a
# weighted sum of the two best-window cosines, for several weights. Two tables: VLAD with one bank
# of 60° windows, then with the default four banks; MobileNetV2 has one bank of 60° windows in both.
# A third table replays the default re-ranking over the four-bank fused order.
#
#   scripts/fused.sh DEV_DIR [WEIGHT...]     # e.g. scripts/fused.sh /tmp/dev13 0 0.25 0.5 1
#
# DEV_DIR is scripts/dev_protocols.sh's OUT_DIR (its odd/ query sets are reused); galleries and
# predictions are kept there and reused.
set -euo pipefail
dev=${1:?usage: scripts/fused.sh DEV_DIR [WEIGHT...]}
shift
bin=${PANOLOC_BIN:-$(dirname "$0")/../target/release/panoloc}
# Indexes (once) and evaluates (once) a configuration; prints its gallery's path.
gallery_for() {
    local flags
    read -ra flags <<< "$1"
    DEV_INDEX_ONLY=1 "$(dirname "$0")/dev_protocols.sh" "$dev" "${flags[@]}" > /dev/null
    local gallery
    gallery="$dev/odd/$(echo "g ${flags[*]}" | tr -c 'a-zA-Z0-9\n' '_')"
    for protocol in synthetic hard neighbour; do
        local pred="$gallery.all.$protocol.jsonl"
        [ -f "$pred" ] || "$bin" eval --gallery "$gallery" --queries "$dev/odd/q_$protocol/queries.csv" \
            --rerank 0 --exact --predictions-top 100000 --predictions "$pred" --json > /dev/null
    done
    echo "$gallery"
}
mobilenet=$(gallery_for "--model mobilenetv2 --banks none --local-features false")
one_bank=$(gallery_for "--model dinov2-s14 --block 7 --facet value --aggregator vlad --fov 60 --banks none --local-features false")
four_banks=$(gallery_for "--banks 60@20,45,90")
echo "## VLAD, one bank of 60° windows (A), fused with MobileNetV2 GAP (B)"
python3 "$(dirname "$0")/fused.py" "$dev/odd" "$one_bank" "$mobilenet" "$@"
echo "## VLAD, the default four banks (A), fused with MobileNetV2 GAP (B)"
python3 "$(dirname "$0")/fused.py" "$dev/odd" "$four_banks" "$mobilenet" "$@"
# The default's re-ranking over the fused order: A's local-match bonus for its top 100.
for protocol in synthetic hard neighbour; do
    pred="$four_banks.rerank100.$protocol.jsonl"
    [ -f "$pred" ] || "$bin" eval --gallery "$four_banks" --queries "$dev/odd/q_$protocol/queries.csv" \
        --rerank 100 --predictions-top 100 --predictions "$pred" --json > /dev/null
done
echo "## the same, re-ranked as the default does (K = 20, W = 1.5)"
python3 "$(dirname "$0")/fused.py" "$dev/odd" "$four_banks" "$mobilenet" "$@" --rerank
