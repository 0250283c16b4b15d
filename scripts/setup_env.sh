#!/usr/bin/env bash
# Set up prenom_warp from nothing: system library, virtual environment, torch,
# the package (editable) and its test dependencies. Safe to run again.
#
#   bash scripts/setup_env.sh
#
# torch: a CUDA build where `nvidia-smi` sees a GPU, otherwise torch==2.13.0
# (the CPU build where the machine provides it locally). To get the small CPU
# wheel on another CPU-only machine, point TORCH_INDEX_URL at PyTorch's CPU
# wheel index; TORCH_SPEC overrides the requirement itself (e.g. "torch==2.9.1").
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python3}"

# open3d's wheel links against libusb-1.0 (Debian package libusb-1.0-0).
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so'; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "[setup] installing libusb-1.0-0 for open3d"
    apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    echo "[setup] warning: libusb-1.0 not found; open3d (ICP in the mapper) will not import." >&2
    echo "[setup]          install it with: sudo apt-get install libusb-1.0-0" >&2
  fi
fi

[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
PIP=(.venv/bin/python -m pip install -q --disable-pip-version-check)

if ! .venv/bin/python -c 'import torch' >/dev/null 2>&1; then
  if [ -n "${TORCH_SPEC:-}" ]; then
    spec="$TORCH_SPEC"
  elif command -v nvidia-smi >/dev/null && nvidia-smi -L >/dev/null 2>&1; then
    spec="torch"  # PyPI's Linux wheel is a CUDA build
  else
    spec="torch==2.13.0"
  fi
  echo "[setup] installing $spec"
  "${PIP[@]}" ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"} "$spec"
fi

echo "[setup] installing prenom-warp[test] (editable)"
"${PIP[@]}" -e ".[test]" 2>&1 | grep -v '^WARNING: Location' || true
.venv/bin/python -c 'import prenom_warp, prenom_warp.kernels, torch, warp; print("[setup] ok: torch", torch.__version__, "warp", warp.__version__)'
