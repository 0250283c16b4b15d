#!/usr/bin/env bash
# Issue 4's GPU target ("task generation well under a second"): bench_tasks.py on CUDA.
# Same environment as gpu_session.sh (warp-lang and trimesh from /tmp/site, no open3d,
# no pip-install); runs from the repository root; results under $OUT (build/gpu if unset).
#   PRENOM_COMMIT=<hash> bash benchmarks/gpu_tasks.sh
# About 2 minutes on an H100 host: the first (cold) task compiles the ray-cast kernel
# for CUDA (~10-30 s without a warm /tmp/warpcache), then 1 + 5 mug tasks at the
# TaskConfig defaults (640x480, 30-61 views), 1 + 5 with ScanNet-like noise, and
# 1 + 2 tasks of each of the nine categories (each shape generated on first use).
set -uo pipefail
OUT="${OUT:-build/gpu}"
mkdir -p "$OUT"
export PYTHONPATH="/tmp/site:$PWD${PYTHONPATH:+:$PYTHONPATH}" WARP_CACHE_PATH=/tmp/warpcache PYTHONUNBUFFERED=1
made_link=0
[ -e prenom_warp/kernels ] || { ln -s ../kernels prenom_warp/kernels && made_link=1; }
log="$OUT/gpu_tasks.log"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee -a "$log"
python3 benchmarks/bench_tasks.py --device cuda --tasks 5 --out "$OUT/tasks_cuda.json" 2>&1 | tee -a "$log"
python3 benchmarks/bench_tasks.py --device cuda --tasks 5 --noise scannet --out "$OUT/tasks_cuda_noise.json" 2>&1 | tee -a "$log"
python3 benchmarks/bench_tasks.py --device cuda --tasks 2 --categories all --out "$OUT/tasks_cuda_all.json" 2>&1 | tee -a "$log"
[ "$made_link" = 1 ] && rm -f prenom_warp/kernels
exit 0
