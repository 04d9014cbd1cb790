#!/usr/bin/env bash
# Issue 14's GPU run, on the lent machine after the wheels (see bench/NOTES-warp.md, v7): the
# card; a first check that the v4 dense kernels match the reference on warp-cuda; the backend
# benchmark with v3 and v4 evaluation side by side and each figure's share of the write floor;
# then the Warp CUDA tests. Logs and JSON go to $OUT (default ./gpu-out).
set -uo pipefail
out=${OUT:-gpu-out}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.max.sm --format=csv | tee "$out/card.txt"
nproc | sed 's/^/cores: /' | tee -a "$out/card.txt"
timeout 120 python3 -m pytest -q -x -p no:cacheprovider tests/test_warp.py -k "dense and cuda" \
  2>&1 | tee "$out/gpu-dense-tests.log" | tail -4
timeout 330 python3 bench/bench_backends.py --backends warp-cuda --sizes 256,512 --repeats 5 \
  --json "$out/gpu-kernels.json" 2>&1 | grep -v '^Module' | tee "$out/gpu-kernels.log"
BEZIER_BATCH_BACKENDS=warp-cuda timeout 120 python3 -m pytest -q -x -p no:cacheprovider \
  tests/test_backends.py tests/test_warp.py 2>&1 | tee "$out/gpu-tests.log" | tail -6
