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

# PACS integration tests (tests/pacs_orthanc.rs) run a real Orthanc with its
# DICOMweb plugin. Debian/Ubuntu packages, installed when running as root
# (CI); elsewhere the tests print why they skipped.
if ! { [ -x /usr/sbin/Orthanc ] && [ -e /usr/share/orthanc/plugins/libOrthancDicomWeb.so ]; }; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    # a system Orthanc service the package may start listens on 8042; the tests use free ports
    DEBIAN_FRONTEND=noninteractive apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq orthanc orthanc-dicomweb
  else
    echo "setup.sh: not root or no apt-get: install orthanc and orthanc-dicomweb for the PACS tests" >&2
  fi
fi

# The /ui/ viewer's browser tests (tests/ui_browser.rs) drive the Debian
# chromium (software WebGL, SwiftShader) with puppeteer-core, installed with
# the viewer's pinned niivue from ui/package-lock.json (npm ci verifies every
# tarball against the lock file's integrity; nothing else is fetched, no
# browser is downloaded). The page itself serves ui/vendor/niivue-*.umd.js,
# embedded at build time; tests/ui_assets.rs checks it equals the installed
# package's dist/niivue.umd.js (after a version bump: npm install in ui/, then
# cp ui/node_modules/@niivue/niivue/dist/niivue.umd.js ui/vendor/niivue-<version>.umd.js).
if ! command -v chromium >/dev/null 2>&1 || ! command -v npm >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    missing="chromium"
    command -v npm >/dev/null 2>&1 || missing="$missing nodejs npm"
    # shellcheck disable=SC2086
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $missing >/dev/null \
      || { DEBIAN_FRONTEND=noninteractive apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $missing >/dev/null; }
  else
    echo "setup.sh: not root or no apt-get: install chromium, nodejs and npm for the browser tests (tests/ui_browser.rs fails without them)" >&2
  fi
fi
if command -v npm >/dev/null 2>&1; then
  # skip when node_modules was installed after the lock file last changed
  if ! [ ui/node_modules/.package-lock.json -nt ui/package-lock.json ]; then
    (cd ui && PUPPETEER_SKIP_DOWNLOAD=1 npm ci --no-audit --no-fund --loglevel=error)
  fi
fi
# OIDC tests (tests/auth_oidc.rs) run a real mock OpenID provider on loopback
# (npm oauth2-mock-server, pinned in tests/oidc/package-lock.json); without
# node/npm that test prints why it skipped.
if command -v npm >/dev/null 2>&1; then
  [ -d tests/oidc/node_modules/oauth2-mock-server ] \
    || npm ci --prefix tests/oidc --no-audit --no-fund --loglevel=error
else
  echo "setup.sh: npm not found: install nodejs/npm for the OIDC provider test" >&2
fi
