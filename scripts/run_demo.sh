#!/usr/bin/env bash
# Set up (if needed) and run the main job on its embedded default (no data to
# download). For now: the kernel benchmark on this machine's devices.
#   bash scripts/run_demo.sh [extra args]
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh
export WARP_CACHE_PATH="${WARP_CACHE_PATH:-$PWD/build/warp-cache}"
# On a CPU-only machine the small sizes (4096 x 32, table 2^15) keep the torch
# twins' side of the comparison to a couple of minutes.
quick=()
.venv/bin/python -c 'import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)' || quick=(--quick)
exec .venv/bin/python benchmarks/bench_kernels.py --out build/bench "${quick[@]}" "$@"
