#!/usr/bin/env bash
# The issue-15 service check: N cases of a phantom cohort through a real
# `cardiofuse serve` (uploads over HTTP, automatic jobs, truth passed with the
# job so the report carries the truth metrics). Even cases upload NIfTI, odd
# ones the phantom's DICOM (CT series + NM object, zipped).
#   scripts/service_sample.sh COHORT_DIR [N=5] [OUT=service-sample.csv]
# Needs a release build, jq, zip and ORT_DYLIB_PATH (scripts/setup.sh).
set -euo pipefail
COHORT="$1"; N="${2:-5}"; OUT="${3:-service-sample.csv}"
BIN="$PWD/target/release/cardiofuse"
WORK="$(mktemp -d)"; PID=""
cleanup() { [ -n "$PID" ] && kill "$PID" 2>/dev/null; rm -rf "$WORK"; }
trap cleanup EXIT
PORT="$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')"
BASE="http://127.0.0.1:$PORT"
"$BIN" serve --bind "127.0.0.1:$PORT" --data-dir "$WORK/data" --min-free-disk-bytes 0 >"$WORK/server.log" 2>&1 &
PID=$!
for _ in $(seq 1 100); do curl -fsS "$BASE/healthz" >/dev/null 2>&1 && break; sleep 0.2; done
upload() { curl -fsS -F "file=@$1" -F "modality=$2" "$BASE/v1/studies" | jq -r .id; }
echo "case,format,state,seconds,truth_mpe_correspondence_mm,truth_ae_deg,truth_mge_mm,truth_mpe_mm,error" >"$OUT"
i=0
for dir in $(ls -d "$COHORT"/case_* | head -n "$N"); do
  case="$(basename "$dir")"
  if [ $((i % 2)) -eq 0 ]; then
    fmt=nifti; cta="$(upload "$dir/cta.nii.gz" CT)"; spect="$(upload "$dir/spect.nii.gz" NM)"
  else
    fmt=dicom
    (cd "$dir/dicom" && zip -qr "$WORK/$case-cta.zip" cta)
    cta="$(upload "$WORK/$case-cta.zip" CT)"; spect="$(upload "$dir/dicom/spect.dcm" NM)"
  fi
  jq -n --arg c "$cta" --arg s "$spect" --slurpfile t "$dir/truth.json" \
    '{cta_study_id: $c, spect_study_id: $s, truth: $t[0]}' >"$WORK/job.json"
  start=$(date +%s.%N)
  job="$(curl -fsS -H 'Content-Type: application/json' -d @"$WORK/job.json" "$BASE/v1/jobs" | jq -r .id)"
  while :; do
    state="$(curl -fsS "$BASE/v1/jobs/$job" | jq -r .state)"
    case "$state" in succeeded|failed|cancelled) break;; esac
    sleep 0.5
  done
  secs=$(python3 -c "import time; print(round(time.time() - $start, 1))")
  curl -fsS "$BASE/v1/jobs/$job" >"$WORK/$case.json"
  metric() { jq -r --arg n "registration.$1" '[.metrics[]? | select(.name == $n) | .value][0] // ""' "$WORK/$case.json"; }
  err="$(jq -r '.problem.detail // .error.detail // ""' "$WORK/$case.json" | tr ',\n' '; ')"
  echo "$case,$fmt,$state,$secs,$(metric truth_mpe_correspondence),$(metric truth_ae),$(metric truth_mge),$(metric truth_mpe),$err" | tee -a "$OUT"
  i=$((i + 1))
done
