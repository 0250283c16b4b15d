#!/usr/bin/env bash
# Set up (if needed) and run the main job on its embedded default (no data to
# download). For now: the kernel benchmark on this machine's devices.
#   bash scripts/run_demo.sh [extra args]
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh
export WARP_CACHE_PATH="${WARP_CACHE_PATH:-$PWD/build/warp-cache}"
exec .venv/bin/python benchmarks/bench_kernels.py --out build/bench "$@"
