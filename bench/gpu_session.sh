#!/usr/bin/env bash
# The GPU session's runs on the lent machine, after the wheels (../shared/tools/device-wheels.sh
# runs 1 and 2; then `source .whl3/install.sh`). Writes logs and JSON into $OUT (default
# ./gpu-out). Part `tests`: the card and the Warp CUDA tests (the copy overlap and the CLI's
# dispatcher on the GPU included); part `bench`: the dispatcher with overlapped vs synchronous
# copies, and end to end vs the encode ceiling with writer processes (every codec and dtype),
# steady-state rates, medians of 3. No argument: both.
set -uo pipefail
part=${1:-all}
out=${OUT:-gpu-out}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
if [[ $part == tests || $part == all ]]; then
  nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.max.sm --format=csv | tee "$out/card.txt"
  nproc | sed 's/^/cores: /' | tee -a "$out/card.txt"
  BEZIER_BATCH_BACKENDS=warp-cuda timeout 240 python3 -m pytest -q -x -p no:cacheprovider \
    tests/test_warp.py tests/test_backends.py tests/test_dispatch.py 2>&1 | tee "$out/gpu-tests.log" | tail -6
fi
if [[ $part == bench || $part == all ]]; then
  # steady-state rates, median of 3, one call per grid (each within the device's 10 minutes)
  for grid_faces in "256 6000" "512 4000"; do
    set -- $grid_faces
    timeout 290 python3 bench/bench_dispatch.py --faces "$2" --backend warp-cuda --grids "$1" \
      --pools process --repeats 3 --kernel-only --json "$out/gpu-dispatch-steady-$1.json" 2>&1 \
      | grep -v '^Module' | tee "$out/gpu-dispatch-steady-$1.log" | tail -10
  done
fi
