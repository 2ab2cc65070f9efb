#!/usr/bin/env bash
# Window banks (issue 13), measured by replay on the odd (training) split: the default encoder's
# galleries at several gnomonic FoVs (and pitches) over the same panoramas, each evaluated on the
# dev protocols' query sets of scripts/dev_protocols.sh with `eval --predictions`; then
# scripts/window_banks.py fuses them as a bank would (a panorama scores as its best window over
# every bank; or, with the query's FoV as EXIF would give it, only the bank nearest that FoV).
#
#   scripts/window_banks.sh DEV_DIR [BANK...]     # BANK as fov[:pitch], default 45 60 90
#   scripts/window_banks.sh /tmp/dev13 45 60 90 60:20
#
# DEV_DIR is scripts/dev_protocols.sh's OUT_DIR (its odd/ query sets are reused). Galleries are
# indexed without local features (re-ranking is not part of this replay) and kept for reuse.
set -euo pipefail
dev=${1:?usage: scripts/window_banks.sh DEV_DIR [fov[:pitch]...]}
shift
banks=("$@")
[ ${#banks[@]} -gt 0 ] || banks=(45 60 90)
bin=${PANOLOC_BIN:-$(dirname "$0")/../target/release/panoloc}
encoder=(--model dinov2-s14 --block 7 --facet value --aggregator vlad)
args=()
for bank in "${banks[@]}"; do
    fov=${bank%%:*}
    pitch=0
    [[ "$bank" == *:* ]] && pitch=${bank#*:}
    flags=("${encoder[@]}" --fov "$fov" --local-features false)
    [ "$pitch" = 0 ] || flags+=(--pitch "$pitch")
    # dev_protocols.sh renders the query sets and indexes once (the gallery is reused on a second run).
    DEV_INDEX_ONLY=1 "$(dirname "$0")/dev_protocols.sh" "$dev" "${flags[@]}" > /dev/null
    gallery="$dev/odd/$(echo "g ${flags[*]}" | tr -c 'a-zA-Z0-9\n' '_')"
    for protocol in synthetic hard neighbour; do
        pred="$gallery.$protocol.jsonl"
        [ -f "$pred" ] || "$bin" eval --gallery "$gallery" --queries "$dev/odd/q_$protocol/queries.csv" \
            --rerank 0 --predictions "$pred" --json > /dev/null
    done
    args+=("$bank=$gallery")
done
python3 "$(dirname "$0")/window_banks.py" "$dev/odd" "${args[@]}"
