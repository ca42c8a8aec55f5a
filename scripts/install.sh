#!/usr/bin/env bash
# Install powerbeam (editable) and its dependencies into the current Python.
#   scripts/install.sh          runtime dependencies
#   scripts/install.sh --test   plus the test tools (pytest, hypothesis, ruff, protoc, ...) and the lab drivers
#                               libraries (the "hardware" extra: Aravis 0.8 through PyGObject, PyVISA), with
#                               the Debian packages they need (docs/hardware.md, "The lab rig")
# torch: when no torch is installed, take exactly 2.13.0 first. On this machine kind
# pip finds that CPU wheel on disk; any other resolution of "torch" would download a
# multi-GB CUDA build. An already installed torch (e.g. a CUDA build on a GPU host) is kept.
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-python3}"
extras=""
[ "${1:-}" = "--test" ] && extras="[test,hardware]"

# The hardware extra: Aravis's typelib, and what PyGObject builds against (it has no wheel for this GLib).
DEBS="gir1.2-aravis-0.8 libaravis-0.8-0 libgirepository1.0-dev libcairo2-dev pkg-config"
if [ -n "$extras" ] && ! dpkg -s $DEBS >/dev/null 2>&1; then
  if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $DEBS >/dev/null
  else
    echo "scripts/install.sh --test needs the Debian packages: $DEBS (apt-get install as root)" >&2
    exit 1
  fi
fi

if ! "$PY" -c "import torch" >/dev/null 2>&1; then
  "$PY" -m pip install --quiet "torch==2.13.0"
fi
"$PY" -m pip install --quiet -e ".${extras}"
# pyenv puts console scripts behind shims that exist only after a rehash.
if command -v pyenv >/dev/null 2>&1; then pyenv rehash; fi
"$PY" -c "import torch, zenoh, mcap, pyfftw, numba; print('powerbeam installed: torch', torch.__version__)"
if [ -n "$extras" ]; then
  "$PY" -c "import gi; gi.require_version('Aravis', '0.8'); from gi.repository import Aravis; import pyvisa, pyvisa_py, pyvisa_sim; print('lab drivers: Aravis 0.8, pyvisa', pyvisa.__version__)"
fi
# numba compiles the plant's kernels into __pycache__ on their first use (a few seconds); do it now, once,
# rather than inside the first plant a user or a test starts.
"$PY" -c "from plant import kernels, spot; kernels.warm_up(); spot.warm_up()"
