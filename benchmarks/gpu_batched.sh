#!/usr/bin/env bash
# GPU stage of the batched multi-object trainer and the hash-encoding backward
# variants (issue 10): their CUDA tests, then bench_hash_backward.py and
# bench_batched.py; results under $OUT (build/gpu if unset). Same machine
# set-up as benchmarks/gpu_session.sh (warp-lang etc. from /tmp/site, no
# open3d, run from the repository root). About 3-5 minutes, most of it
# NVRTC compiling the kernel modules on first use.
#   PRENOM_COMMIT=<hash> bash benchmarks/gpu_batched.sh
set -uo pipefail
OUT="${OUT:-build/gpu}"
mkdir -p "$OUT"
export PYTHONPATH="/tmp/site:$PWD${PYTHONPATH:+:$PYTHONPATH}" WARP_CACHE_PATH=/tmp/warpcache PYTHONUNBUFFERED=1
made_link=0
if [ ! -e prenom_warp/kernels ]; then ln -s ../kernels prenom_warp/kernels && made_link=1; fi
log="$OUT/gpu_batched.log"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee -a "$log"
# -k cuda: the CUDA cases (every backward variant against the twin, the
# batched op against one launch per object, the batched trainer against
# separate trainers).
python3 -m pytest -q -k cuda -p no:cacheprovider tests/test_hash_encoding.py tests/test_batched.py 2>&1 | tee -a "$log" | tail -8
python3 benchmarks/bench_hash_backward.py --device cuda --out "$OUT/hash_backward_cuda.json" 2>&1 | tee -a "$log"
python3 benchmarks/bench_batched.py --device cuda --out "$OUT/batched_cuda.json" 2>&1 | tee -a "$log"
if [ "$made_link" = 1 ]; then rm -f prenom_warp/kernels; fi
