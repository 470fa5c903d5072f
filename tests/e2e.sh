#!/usr/bin/env bash
# End-to-end check of a real `cardiofuse serve` with curl only on the HTTP side:
# upload two NIfTI studies (written by nibabel, an independent writer), submit a
# scanner-geometry job, poll it, download every artifact and check its sha256,
# check the fused voxels against the analytic field with nibabel, then kill -9
# the server with a job queued, restart it, and see the job finish; finally
# SIGTERM must stop it cleanly. The server runs with `--auth static`: the
# tokens come from `cardiofuse tokens create`, and at the end every patient-data
# request of the run must have its audit row and `cardiofuse audit verify` must pass.
set -euo pipefail
cd "$(dirname "$0")/.."

PY="${CARDIOFUSE_TEST_PYTHON:-}"
if [ -z "$PY" ]; then
  if [ -x .venv/bin/python ]; then PY=.venv/bin/python; else
    echo "e2e: SKIPPED: CARDIOFUSE_TEST_PYTHON is unset and .venv is missing (run scripts/setup.sh)"; exit 0
  fi
fi
"$PY" -c "import nibabel, numpy" || { echo "e2e: FAIL: $PY cannot import nibabel/numpy" >&2; exit 1; }

cargo build --locked --quiet --bin cardiofuse
BIN="$PWD/target/debug/cardiofuse"
WORK="$(mktemp -d)"
PID=""
cleanup() {
  if [ -n "$PID" ] && kill -0 "$PID" 2>/dev/null; then kill -9 "$PID" 2>/dev/null || true; fi
  rm -rf "$WORK"
}
trap cleanup EXIT
fail() { echo "e2e: FAIL: $*" >&2; [ -f "$WORK/server.log" ] && tail -n 40 "$WORK/server.log" >&2; exit 1; }

PORT="$("$PY" -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')"
BASE="http://127.0.0.1:$PORT"
DATA="$WORK/data"

start_server() { # extra serve flags
  "$BIN" serve --auth static --bind "127.0.0.1:$PORT" --data-dir "$DATA" --min-free-disk-bytes 0 \
    --lease-ms 3000 --heartbeat-ms 500 --poll-ms 100 --log-format json "$@" >>"$WORK/server.log" 2>&1 &
  PID=$!
  for _ in $(seq 1 100); do
    curl -fsS -H "$AUTH" "$BASE/healthz" >/dev/null 2>&1 && return 0
    kill -0 "$PID" 2>/dev/null || fail "server exited during start-up"
    sleep 0.1
  done
  fail "server did not answer /healthz"
}

# --- tokens: a submitter for the workflow, an admin for /metrics and the audit trail
TOKEN="$("$BIN" tokens create --data-dir "$DATA" --tenant e2e --role submitter --label e2e 2>/dev/null)" \
  || fail "tokens create failed"
ADMIN="$("$BIN" tokens create --data-dir "$DATA" --tenant e2e --role admin 2>/dev/null)" || fail "tokens create failed"
AUTH="Authorization: Bearer $TOKEN"

# --- inputs: RAS affines as nibabel writes them; value = analytic field of the LPS position
"$PY" - "$WORK" <<'PYEOF'
import sys, numpy as np, nibabel as nib
out = sys.argv[1]
def field(lps):  # linear, so trilinear resampling reproduces it exactly
    return 100.0 + 0.5 * lps[..., 0] - 0.25 * lps[..., 1] + 0.75 * lps[..., 2]
def make(dims, spacing, origin_lps, name, values=field):
    # index -> LPS is diag(spacing) + origin; NIfTI stores RAS = diag(-1,-1,1) * LPS
    aff = np.diag([-spacing[0], -spacing[1], spacing[2], 1.0])
    aff[:3, 3] = [-origin_lps[0], -origin_lps[1], origin_lps[2]]
    ijk = np.stack(np.meshgrid(*[np.arange(d) for d in dims], indexing="ij"), -1).astype(float)
    lps = ijk * spacing + origin_lps
    img = nib.Nifti1Image(values(lps).astype(np.float32), aff)
    img.set_sform(aff, code=1); img.set_qform(aff, code=1)
    nib.save(img, f"{out}/{name}")
# the CTA holds other (HU-like) values, so a result that copied it would fail
make((24, 20, 16), np.array([2.0, 2.0, 2.5]), np.array([-24.0, -20.0, -20.0]), "cta.nii.gz",
     values=lambda lps: -1000.0 + 3.0 * lps[..., 2])
make((16, 16, 14), np.array([4.5, 4.5, 4.5]), np.array([-36.0, -36.0, -30.0]), "spect.nii.gz")
PYEOF

start_server
[ "$(curl -s -o /dev/null -w '%{http_code}' "$BASE/v1/studies")" = 401 ] || fail "no token was not 401"
[ "$(curl -s -o /dev/null -w '%{http_code}' -H "$AUTH" "$BASE/metrics")" = 403 ] || fail "a submitter read /metrics"

upload() { # file modality -> study id
  local body
  body="$(curl -fsS -H "$AUTH" -F "file=@$1" -F "modality=$2" "$BASE/v1/studies")" || fail "upload of $1 failed"
  [ "$(jq -r .sha256 <<<"$body")" = "$(sha256sum "$1" | cut -d' ' -f1)" ] || fail "sha256 of $1 differs"
  jq -r .id <<<"$body"
}
CTA="$(upload "$WORK/cta.nii.gz" CT)"
SPECT="$(upload "$WORK/spect.nii.gz" NM)"
echo "e2e: uploaded CTA $CTA and SPECT $SPECT"

BODY="{\"cta_study_id\":\"$CTA\",\"spect_study_id\":\"$SPECT\",\"method\":\"scanner\",\"interpolation\":\"trilinear\"}"
HDRS="$WORK/submit.headers"
curl -fsS -H "$AUTH" -D "$HDRS" -o "$WORK/job.json" -H 'Content-Type: application/json' -H 'Idempotency-Key: e2e-1' \
  -d "$BODY" "$BASE/v1/jobs" || fail "submit failed"
grep -qi '^HTTP/1.1 202' "$HDRS" || fail "submit was not 202"
LOCATION="$(grep -i '^location:' "$HDRS" | tr -d '\r' | cut -d' ' -f2)"
JOB="$(jq -r .id "$WORK/job.json")"
[ "$(curl -fsS -H "$AUTH" -H 'Content-Type: application/json' -H 'Idempotency-Key: e2e-1' -d "$BODY" "$BASE/v1/jobs" | jq -r .id)" = "$JOB" ] \
  || fail "idempotent resubmission returned another job"

poll() { # job-url [tenths of a second] -> final state
  local state=""
  for _ in $(seq 1 "${2:-600}"); do
    state="$(curl -fsS -H "$AUTH" "$BASE$1" | jq -r .state)"
    case "$state" in succeeded|failed|cancelled) echo "$state"; return 0 ;; esac
    sleep 0.1
  done
  echo "timeout($state)"
}
STATE="$(poll "$LOCATION")"
[ "$STATE" = succeeded ] || fail "job ended $STATE: $(curl -fsS -H "$AUTH" "$BASE$LOCATION")"
echo "e2e: job $JOB succeeded"

curl -fsS -H "$AUTH" "$BASE/v1/jobs/$JOB/artifacts" >"$WORK/artifacts.json"
[ "$(jq '.items | length' "$WORK/artifacts.json")" -eq 11 ] || fail "expected 11 artifacts (4 DICOM)"
jq -c '.items[]' "$WORK/artifacts.json" | while read -r a; do
  name="$(jq -r .name <<<"$a")"; want="$(jq -r .sha256 <<<"$a")"
  curl -fsS -H "$AUTH" -D "$WORK/$name.headers" -o "$WORK/$name" "$BASE$(jq -r .href <<<"$a")" || fail "download $name"
  [ "$(sha256sum "$WORK/$name" | cut -d' ' -f1)" = "$want" ] || fail "sha256 of $name differs"
  grep -qi "^etag: \"$want\"" "$WORK/$name.headers" || fail "ETag of $name is not its sha256"
done
echo "e2e: artifacts downloaded, sha256 verified"

"$PY" - "$WORK" <<'PYEOF' || fail "fused volume does not match the analytic field"
import sys, numpy as np, nibabel as nib
w = sys.argv[1]
img = nib.load(f"{w}/spect_on_cta.nii.gz"); cta = nib.load(f"{w}/cta.nii.gz")
assert img.shape == cta.shape, (img.shape, cta.shape)
assert np.allclose(img.affine, cta.affine, atol=1e-4), (img.affine, cta.affine)
ijk = np.stack(np.meshgrid(*[np.arange(d) for d in img.shape], indexing="ij"), -1).astype(float)
ras = ijk @ img.affine[:3, :3].T + img.affine[:3, 3]
lps = ras * np.array([-1.0, -1.0, 1.0])
expected = 100.0 + 0.5 * lps[..., 0] - 0.25 * lps[..., 1] + 0.75 * lps[..., 2]
err = np.abs(np.asarray(img.dataobj, dtype=np.float64) - expected).max()
assert err < 1e-2, f"max error {err}"
print(f"e2e: fused voxels match the field (max error {err:.2e})")
PYEOF

# --- the automatic chain on a phantom: segmentation (ONNX Runtime), landmarks,
# coarse, BCPD++ with an ICP comparison, fusion; truth metrics in the job
"$BIN" phantom --out "$WORK/ph" --seed 11 --preset small >/dev/null || fail "phantom generation failed"
PCTA="$(upload "$WORK/ph/cta.nii.gz" CT)"
PSPECT="$(upload "$WORK/ph/spect.nii.gz" NM)"
jq -n --arg c "$PCTA" --arg s "$PSPECT" --slurpfile t "$WORK/ph/truth.json" \
  '{cta_study_id: $c, spect_study_id: $s, method: "bcpd++", compare_methods: ["icp"], truth: $t[0]}' >"$WORK/auto.json"
AUTO="$(curl -fsS -H "$AUTH" -H 'Content-Type: application/json' -d @"$WORK/auto.json" "$BASE/v1/jobs" | jq -r .id)" \
  || fail "automatic job submission failed"
STATE="$(poll "/v1/jobs/$AUTO" 6000)"
[ "$STATE" = succeeded ] || fail "automatic job ended $STATE: $(curl -fsS -H "$AUTH" "$BASE/v1/jobs/$AUTO")"
curl -fsS -H "$AUTH" "$BASE/v1/jobs/$AUTO" >"$WORK/auto_job.json"
jq -e '[.metrics[] | select(.name == "registration.truth_ae" and .value < 15)] | length == 1' "$WORK/auto_job.json" >/dev/null \
  || fail "automatic job: apex angle against the truth missing or above 15 degrees: $(jq -c .metrics "$WORK/auto_job.json")"
mkdir -p "$WORK/auto"
for name in spect_on_cta.nii.gz displacement.nii.gz transform.tfm report.html report.json polar_map.png polar_map.dcm; do
  curl -fsS -H "$AUTH" -o "$WORK/auto/$name" "$BASE/v1/jobs/$AUTO/artifacts/$name" || fail "download $name of the automatic job"
done
if command -v dciodvfy >/dev/null 2>&1; then
  ! dciodvfy "$WORK/auto/polar_map.dcm" 2>&1 | grep -q '^Error' || fail "polar_map.dcm fails dciodvfy"
fi
"$PY" - "$WORK" <<'PYEOF' || fail "automatic job outputs do not open with the CTA geometry"
import sys, numpy as np, nibabel as nib
w = sys.argv[1]
fused = nib.load(f"{w}/auto/spect_on_cta.nii.gz"); cta = nib.load(f"{w}/ph/cta.nii.gz")
assert fused.shape == cta.shape and np.allclose(fused.affine, cta.affine, atol=1e-3)
assert float(np.asarray(fused.dataobj).max()) > 0
disp = nib.load(f"{w}/auto/displacement.nii.gz")
assert disp.shape[3:] == (1, 3) and disp.header.get_intent()[0] == "vector", (disp.shape, disp.header.get_intent())
print("e2e: automatic job outputs open with the CTA geometry")
PYEOF
echo "e2e: automatic job $AUTO succeeded ($(jq -r '[.metrics[] | select(.name | startswith("registration.truth")) | "\(.name)=\(.value|.*100|round/100)"] | join(" ")' "$WORK/auto_job.json"))"
# both jobs' report.json against the committed schema (the Rust tests always check
# it; here with the test venv's jsonschema)
"$PY" -c "import jsonschema" || fail "$PY has no jsonschema (scripts/setup.sh installs it)"
"$PY" - "$WORK" openapi/report.schema.json <<'PYEOF' || fail "a report.json does not match openapi/report.schema.json"
import json, sys, jsonschema
work, schema = sys.argv[1], json.load(open(sys.argv[2]))
for path in (f"{work}/report.json", f"{work}/auto/report.json"):
    jsonschema.Draft202012Validator(schema).validate(json.load(open(path)))
print("e2e: scanner and automatic report.json match openapi/report.schema.json")
PYEOF

# --- crash: a queued job survives kill -9 of a process that accepted it
kill -TERM "$PID"; wait "$PID" || fail "SIGTERM did not stop the server cleanly"
start_server --max-concurrent-jobs 0
JOB2="$(curl -fsS -H "$AUTH" -H 'Content-Type: application/json' -d "$BODY" "$BASE/v1/jobs" | jq -r .id)"
kill -9 "$PID"; wait "$PID" 2>/dev/null || true
start_server
STATE="$(poll "/v1/jobs/$JOB2")"
[ "$STATE" = succeeded ] || fail "job after kill -9 and restart ended $STATE"
echo "e2e: job $JOB2 finished after kill -9 and restart"

curl -fsS "$BASE/readyz" | jq -e '.status == "ok"' >/dev/null || fail "/readyz not ok"
curl -fsS -H "Authorization: Bearer $ADMIN" "$BASE/metrics" | grep -q '^cardiofuse_jobs{state="succeeded"} 3$' || fail "/metrics does not count 3 succeeded jobs"

# --- every access of the run left its audit row
audit_count() { # action -> rows of tenant e2e served with that action
  curl -fsS -G -H "Authorization: Bearer $ADMIN" --data-urlencode "action=$1" \
    --data-urlencode tenant=e2e --data-urlencode outcome=allowed --data-urlencode limit=500 \
    "$BASE/v1/audit" | jq '.items | length'
}
[ "$(audit_count 'POST /v1/studies')" -eq 4 ] || fail "expected 4 upload audit rows"
[ "$(audit_count 'POST /v1/jobs')" -eq 4 ] || fail "expected 4 job submission audit rows (one a replay)"
[ "$(audit_count 'GET /v1/jobs/{id}/artifacts/{name}')" -eq 18 ] || fail "expected 18 artifact download audit rows"
[ "$(audit_count 'GET /v1/jobs/{id}/artifacts')" -ge 19 ] || fail "artifact listing rows missing"
curl -fsS -G -H "Authorization: Bearer $ADMIN" --data-urlencode outcome=denied "$BASE/v1/audit" \
  | jq -e '[.items[] | select(.status == 401 and .actor == "-")] | length >= 1' >/dev/null || fail "the refused request has no audit row"

kill -TERM "$PID"
wait "$PID" || fail "SIGTERM did not stop the server cleanly"
PID=""
"$BIN" audit verify --data-dir "$DATA" >/dev/null || fail "audit verify failed"
echo "e2e: audit trail complete and its hash chain verifies"
echo "e2e: OK"
