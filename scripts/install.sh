#!/usr/bin/env bash
# Install powerbeam (editable) and its dependencies into the current Python.
#   scripts/install.sh          runtime dependencies
#   scripts/install.sh --test   plus the test tools (pytest, hypothesis, ruff, protoc, ...)
# torch: when no torch is installed, take exactly 2.13.0 first. On this machine kind
# pip finds that CPU wheel on disk; any other resolution of "torch" would download a
# multi-GB CUDA build. An already installed torch (e.g. a CUDA build on a GPU host) is kept.
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-python3}"
extras=""
[ "${1:-}" = "--test" ] && extras="[test]"

if ! "$PY" -c "import torch" >/dev/null 2>&1; then
  "$PY" -m pip install --quiet "torch==2.13.0"
fi
"$PY" -m pip install --quiet -e ".${extras}"
# pyenv puts console scripts behind shims that exist only after a rehash.
if command -v pyenv >/dev/null 2>&1; then pyenv rehash; fi
"$PY" -c "import torch, zenoh, mcap, pyfftw, numba; print('powerbeam installed: torch', torch.__version__)"
# numba compiles the plant's kernels into __pycache__ on their first use (a few seconds); do it now, once,
# rather than inside the first plant a user or a test starts.
"$PY" -c "from plant import kernels, spot; kernels.warm_up(); spot.warm_up()"
