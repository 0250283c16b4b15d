#!/usr/bin/env bash
# Set up (if needed) and run the test suite on the CPU (and CUDA where present).
#   bash scripts/run_tests.sh [pytest args]
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh
export WARP_CACHE_PATH="${WARP_CACHE_PATH:-$PWD/build/warp-cache}"
set +e
.venv/bin/python -m pytest -q "$@"
rc=$?
set -e
if [ "$rc" = 5 ]; then
  echo "[tests] no tests were collected: that is a failure" >&2
  exit 1
fi
exit "$rc"
