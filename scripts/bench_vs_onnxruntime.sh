#!/usr/bin/env bash
# ONNX Runtime and panoloc on the same encoder networks and input shape, in one run; prints each
# side's ms per crop and panoloc's throughput as a multiple of ONNX Runtime's (docs/BENCHMARKS.md).
# onnxruntime comes from PyPI into a throwaway venv, removed on exit.
#
#   scripts/bench_vs_onnxruntime.sh [--model dinov2-s14|mobilenetv2]... [--batch B]... \
#       [--dinov2-block 1..12|final] [--seconds S] [--threads T]
#   scripts/bench_vs_onnxruntime.sh --batch 1 --batch 24
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
bin=${PANOLOC_BIN:-$root/target/release/panoloc}
[ -x "$bin" ] || { echo "build first: cargo build --release (or set PANOLOC_BIN)" >&2; exit 1; }
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
python3 -m venv "$work/venv"
"$work/venv/bin/pip" install -q --disable-pip-version-check \
    onnxruntime==1.32.0 onnx==1.23.2 numpy==2.4.6 safetensors==0.8.0
# panoloc fetches and verifies its own weights; the MobileNetV2 graph is written from them.
"$bin" models fetch --model mobilenetv2 >&2
home=${PANOLOC_HOME:-$HOME/.cache/panoloc}
"$work/venv/bin/python" "$root/scripts/bench_vs_onnxruntime.py" \
    --panoloc "$bin" --pip "$work/venv/bin/pip" --work "$work" --fixtures "$root/tests/fixtures" \
    --mobilenetv2-weights "$home/models/mobilenetv2.safetensors" "$@"
