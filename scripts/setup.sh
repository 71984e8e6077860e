#!/usr/bin/env bash
# Create .venv (once) and install ants-hil with its development tools into it.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
# CI: Debian's Chromium for the report page's browser test (tests/test_report.py drives it
# with playwright; elsewhere that test is skipped when no chromium is installed).
if [ "${CI:-}" = "true" ] && [ ! -x /usr/bin/chromium ] && command -v apt-get >/dev/null; then
  SUDO=""
  if [ "$(id -u)" != 0 ]; then SUDO="sudo"; fi
  export DEBIAN_FRONTEND=noninteractive
  $SUDO apt-get update -qq
  $SUDO apt-get install -y -qq --no-install-recommends chromium >/dev/null
fi
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --disable-pip-version-check --upgrade pip
.venv/bin/python -m pip install --quiet --disable-pip-version-check -e '.[dev,bench]'
# Compile the numba kernels into their disk cache now, not in the middle of a first run
# (a kernel compiled mid-frame can hold a lockstep world past its deadline; hil/precompile.py).
.venv/bin/python -m hil.precompile
