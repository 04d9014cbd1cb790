#!/usr/bin/env bash
# The GPU session's run on the lent machine, after the wheels (../shared/tools/device-wheels.sh
# runs 1 and 2; this is run 3, after `source .whl3/install.sh`). Writes logs and JSON into
# $OUT (default ./gpu-out): the card, the Warp CUDA tests (copy overlap included), and the
# dispatcher with overlapped vs synchronous copies and end to end vs the encode ceiling.
set -uo pipefail
out=${OUT:-gpu-out}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.max.sm --format=csv | tee "$out/card.txt"
nproc | sed 's/^/cores: /' | tee -a "$out/card.txt"
BEZIER_BATCH_BACKENDS=warp-cuda timeout 200 python3 -m pytest -q -x -p no:cacheprovider \
  tests/test_warp.py tests/test_backends.py tests/test_dispatch.py 2>&1 | tee "$out/gpu-tests.log" | tail -8
timeout 300 python3 bench/bench_dispatch.py --faces 3000 --backend warp-cuda --codecs zip,none,htj2k \
  --dtypes half,float --grids 256,512 --kernel-only --json "$out/gpu-dispatch.json" 2>&1 \
  | tee "$out/gpu-dispatch.log" | tail -24
