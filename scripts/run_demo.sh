#!/usr/bin/env bash
# Set up (if needed) and run the main job on its embedded default, with no
# data to download: `prenom demo` generates a synthetic diorama, maps it,
# evaluates it against the ground-truth meshes and writes a report
# (build/demo/report.html). Extra arguments go to `prenom demo`
# (e.g. --device cuda, --small, --out DIR).
#   bash scripts/run_demo.sh [prenom demo args]
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh
export WARP_CACHE_PATH="${WARP_CACHE_PATH:-$PWD/build/warp-cache}"
exec .venv/bin/prenom demo --out build/demo "$@"
