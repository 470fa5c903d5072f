#!/usr/bin/env bash
# Schemathesis over the served /openapi.json (docs/reliability.md): starts a
# debug server on a fresh data directory with `--auth static` (so the
# authentication checks mean something) and an admin token, runs every check
# with a fixed seed, stops the server. Needs `schemathesis` (scripts/requirements.txt) on PATH or
# in .venv. Extra arguments go to `schemathesis run`.
set -euo pipefail
cd "$(dirname "$0")/.."
ST=${SCHEMATHESIS:-$(command -v schemathesis || echo .venv/bin/schemathesis)}
PORT=${PORT:-18519}
DATA=$(mktemp -d)
cargo build -q
TOKEN=$(target/debug/cardiofuse tokens create --data-dir "$DATA" --tenant drill --role admin)
target/debug/cardiofuse serve --bind "127.0.0.1:$PORT" --data-dir "$DATA" --min-free-disk-bytes 0 --auth static \
  >"$DATA/serve.log" 2>&1 &
SERVER=$!
trap 'kill "$SERVER" 2>/dev/null; wait "$SERVER" 2>/dev/null; rm -rf "$DATA"' EXIT
for _ in $(seq 100); do
  curl -sf "http://127.0.0.1:$PORT/healthz" >/dev/null && break
  sleep 0.1
done
"$ST" run "http://127.0.0.1:$PORT/openapi.json" --checks all --max-examples "${MAX_EXAMPLES:-15}" \
  --header "Authorization: Bearer $TOKEN" --workers 2 --seed "${SEED:-292420635489204024717464057268508111443}" "$@"
