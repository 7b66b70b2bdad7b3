#!/usr/bin/env bash
# One-shot, idempotent set-up: system library for Open3D, a virtual environment, a CPU torch
# build when one is at hand, and the project in editable mode. Safe to re-run.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PY=${PYTHON:-python3}

# Open3D's PyPI wheel links libusb-1.0 at import time.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if command -v apt-get >/dev/null; then
    SUDO=""; [ "$(id -u)" = 0 ] || SUDO="sudo"
    $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null || { $SUDO apt-get update -qq && $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null; }
  else
    echo "setup: please install libusb-1.0 (needed by Open3D) with your system package manager" >&2
  fi
fi

[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
PIP="$VENV/bin/python -m pip"
$PIP install -q --upgrade pip >/dev/null 2>&1 || true

# Prefer a CPU build of torch: pinned 2.13.0 lies on this machine's disk; elsewhere the
# PyTorch CPU index avoids a multi-GB CUDA download. Users with GPUs install their own torch first.
if ! "$VENV/bin/python" -c "import torch" >/dev/null 2>&1; then
  $PIP install -q "torch==2.13.0" 2>/dev/null \
    || $PIP install -q torch --index-url https://download.pytorch.org/whl/cpu \
    || $PIP install -q torch
fi
$PIP install -q -e ".[test]"
