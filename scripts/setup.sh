#!/usr/bin/env bash
# Installs what cardiofuse needs beyond the Rust toolchain, from the package
# registries only: a Python virtual environment (.venv) with the test-time
# reference readers (nibabel, pydicom) and, once segmentation lands, the ONNX
# Runtime shared library. Idempotent: re-running only checks.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
.venv/bin/python -m pip install --quiet --disable-pip-version-check -r scripts/requirements.txt

# dicom3tools' dciodvfy validates every DICOM result object in the tests
# (tests/dicom_results.rs fails on any validator error). Debian/Ubuntu only;
# elsewhere install dicom3tools by hand or the check is skipped with a note.
if ! command -v dciodvfy >/dev/null 2>&1; then
  if command -v apt-get >/dev/null 2>&1; then
    if [ "$(id -u)" -eq 0 ]; then
      apt-get install -y --no-install-recommends dicom3tools >/dev/null \
        || { apt-get update >/dev/null && apt-get install -y --no-install-recommends dicom3tools >/dev/null; }
    elif command -v sudo >/dev/null 2>&1; then
      sudo apt-get install -y --no-install-recommends dicom3tools >/dev/null \
        || { sudo apt-get update >/dev/null && sudo apt-get install -y --no-install-recommends dicom3tools >/dev/null; }
    fi
  fi
  command -v dciodvfy >/dev/null 2>&1 || echo "setup.sh: dciodvfy (dicom3tools) not installed; DICOM validation tests will skip" >&2
fi
