#!/usr/bin/env bash
# Fuzzes the HTTP contract: schemathesis (pinned) generates requests from openapi.yaml, valid and
# invalid, and runs every check on each answer of a panoloc server over a small demo gallery.
#
#   scripts/schemathesis.sh [PANOLOC_BINARY [SCHEMATHESIS_ARGS...]]   default target/debug/panoloc
#
# The venv is cached under $PANOLOC_HOME (default ~/.cache/panoloc); the gallery and the server's
# files live in a temporary directory, removed with the server on any exit. What OpenAPI cannot say
# (a decodable image, a bbox's order, query fields for raw bodies only) scripts/schemathesis_hooks.py
# tells the fuzzer; scripts/schemathesis.toml says which links stateful tests follow. Extra
# arguments go to `schemathesis run` (e.g. --include-operation-id localize to replay one route).
# Exits non-zero on any failure.
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/.." && pwd)
BIN=$(realpath "${1:-$ROOT/target/debug/panoloc}")
shift || true
SCHEMATHESIS=4.32.5
PILLOW=13.0.0
SPEC_VALIDATOR=0.9.0
# Fixed, so a failure replays. EXAMPLES per operation and phase: about 900 requests in all.
SEED=20261225
EXAMPLES=80
CACHE=${PANOLOC_HOME:-$HOME/.cache/panoloc}
VENV=$CACHE/venv-schemathesis

log() { echo "schemathesis.sh: $*" >&2; }

[ -x "$BIN" ] || { log "no panoloc binary at $BIN (cargo build first)"; exit 1; }

# Written last, so a venv that has it is complete and has these pins.
PINS="schemathesis==$SCHEMATHESIS pillow==$PILLOW openapi-spec-validator==$SPEC_VALIDATOR"
if [ "$(cat "$VENV/pins" 2>/dev/null)" != "$PINS" ]; then
  log "installing $PINS into $VENV"
  rm -rf "$VENV"
  python3 -m venv "$VENV"
  # shellcheck disable=SC2086 # one argument a pin
  "$VENV/bin/pip" install -q --disable-pip-version-check $PINS >&2
  echo "$PINS" >"$VENV/pins"
fi
# First the document itself: a stray comma in a YAML flow mapping makes a key that tools ignore.
"$VENV/bin/openapi-spec-validator" "$ROOT/openapi.yaml" >&2

run=$(mktemp -d "${TMPDIR:-/tmp}/panoloc-schemathesis.XXXXXX")
server=
stop() {
  if [ -n "$server" ]; then
    kill "$server" 2>/dev/null || true
    wait "$server" 2>/dev/null || true
  fi
  rm -rf "$run"
}
trap stop EXIT

# CI's cargo test has fetched the demo panoramas; elsewhere `demo` fetches them (and the models).
data=$CACHE/data/geovisio
if [ ! -f "$data/.complete" ]; then
  log "fetching the demo data with panoloc demo"
  "$BIN" demo --no-serve --gallery "$run/demo-gallery" --queries "$run/demo-queries" >&2
fi
# Two panoramas: every route has something to find, and the gallery builds in seconds.
"$BIN" index --gallery "$run/gallery" "$data/1.jpg" "$data/2.jpg" >"$run/index.log" 2>&1 \
  || { cat "$run/index.log" >&2; exit 1; }

token=$(od -An -N16 -tx1 /dev/urandom | tr -d ' \n')
# Port 0: the server picks a free one and prints it. A 10 s request timeout bounds an upload's
# `wait=true` (8 s) while uploads queue for indexing; the client waits twice that, and the
# max_response_time check holds every answer to the server's own bound.
NO_COLOR=1 PANOLOC_ADMIN_TOKEN=$token "$BIN" serve --gallery "$run/gallery" --addr 127.0.0.1:0 --request-timeout-s 10 \
  >"$run/serve.out" 2>"$run/serve.log" &
server=$!
url=
for _ in $(seq 1 600); do
  url=$(sed -n 's/^listening on \(http:[^ ]*\).*/\1/p' "$run/serve.out")
  if [ -n "$url" ] && curl -sf "$url/readyz" >/dev/null; then break; fi
  kill -0 "$server" 2>/dev/null || { cat "$run/serve.log" >&2; exit 1; }
  sleep 0.1
done
curl -sf "$url/readyz" >/dev/null || { log "the server did not turn ready"; cat "$run/serve.log" >&2; exit 1; }
log "serving $run/gallery at $url"

# In the temporary directory: schemathesis would read a schemathesis.toml from its working
# directory and leave its files there. No example database, so a run depends on the seed alone.
cd "$run"
status=0
PANOLOC_FUZZ_PANORAMAS="$data/1.jpg:$data/2.jpg" SCHEMATHESIS_HOOKS="$ROOT/scripts/schemathesis_hooks.py" \
  "$VENV/bin/schemathesis" --config-file "$ROOT/scripts/schemathesis.toml" run "$ROOT/openapi.yaml" \
  --url "$url" -H "Authorization: Bearer $token" --checks all --max-response-time 15 --request-timeout 20 \
  --seed "$SEED" --max-examples "$EXAMPLES" --workers 1 --generation-database none --no-color "$@" \
  || status=$?
if [ "$status" -ne 0 ]; then
  log "failed (exit $status); the server's warnings and errors:"
  grep -E 'WARN|ERROR' "$run/serve.log" | tail -n 20 >&2 || true
fi
exit "$status"
