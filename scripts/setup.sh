#!/usr/bin/env bash
# Set up a virtual environment for GeGS in .venv (idempotent).
#
#   bash scripts/setup.sh          # runtime + the bench's anchors (gegs[bench]: small_gicp, KISS-Matcher)
#   bash scripts/setup.sh --dev    # + test tools (pytest, httpx, playwright, ruff)
#
# TORCH_SPEC picks the torch build (default torch==2.13.0: on this project's machines a CPU wheel on
# local disk; elsewhere pip fetches that version for your platform). VENV picks the folder.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
TORCH_SPEC=${TORCH_SPEC:-torch==2.13.0}
DEV=0
[ "${1:-}" = "--dev" ] && DEV=1

# System libraries: Open3D's wheel links libusb-1.0 and libgomp. The browser test (--dev) drives
# Debian's Chromium through Playwright's Python package (never `playwright install`).
need=()
ldconfig -p 2>/dev/null | grep -q "libusb-1.0.so.0" || need+=(libusb-1.0-0)
ldconfig -p 2>/dev/null | grep -q "libgomp.so.1" || need+=(libgomp1)
if [ "$DEV" = 1 ] && [ ! -x /usr/bin/chromium ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    need+=(chromium)
  else
    echo "setup: note: /usr/bin/chromium is missing; the browser test needs it (apt-get install chromium)" >&2
  fi
fi
if [ ${#need[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "setup: installing system packages: ${need[*]}"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
  else
    echo "setup: please install these system packages first: ${need[*]}" >&2
    exit 1
  fi
fi

if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
fi
# Re-install only when pyproject.toml changed since the last successful set-up of this flavour.
stamp="$VENV/.gegs-setup-$([ "$DEV" = 1 ] && echo dev || echo run)"
if [ -f "$stamp" ] && [ "$stamp" -nt pyproject.toml ]; then
  exit 0
fi
PIP=("$VENV/bin/python" -m pip -q --disable-pip-version-check)
"$VENV/bin/python" -c "import torch" 2>/dev/null || "${PIP[@]}" install "$TORCH_SPEC"
if [ "$DEV" = 1 ]; then
  "${PIP[@]}" install -e ".[dev]"
else
  "${PIP[@]}" install -e ".[bench]"  # `make bench` runs ransac_gicp on small_gicp and the kiss_* baselines
fi
# Compile the Numba kernels into their on-disk cache now (minutes on a fresh clone), not in the first job.
echo "setup: compiling the renderer's kernels (once)"
"$VENV/bin/gegs" warmup
touch "$stamp"
echo "setup: ready ($VENV)"
