#!/usr/bin/env bash
# The GPU session's runs on the lent machine, after the wheels (../shared/tools/device-wheels.sh:
# runs 1..N-1 copy their part; run N `source .whlN/install.sh`). Writes logs and JSON into $OUT
# (default ./gpu-out). Parts (no argument: all):
#   tests     the card and the Warp CUDA tests (backends, kernels, device maps, store decoding)
#   kernels   the backend benchmark: v3 and the dense v8 evaluation side by side, with each
#             figure's share of the write floor (bench/NOTES-warp.md)
#   data      bb.stream vs device-resident evaluate (and the zero-copy DLPack check), the Zarr
#             store vs per-face EXR zip and nets only beside dd
#   dispatch  the dispatcher end to end vs the encode ceiling, steady-state, medians of 3
set -uo pipefail
part=${1:-all}
out=${OUT:-gpu-out}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
want() { [[ $part == all || $part == "$1" ]]; }
if want tests; then
  nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.max.sm --format=csv | tee "$out/card.txt"
  nproc | sed 's/^/cores: /' | tee -a "$out/card.txt"
  BEZIER_BATCH_BACKENDS=warp-cuda timeout 200 python3 -m pytest -q -p no:cacheprovider \
    tests/test_warp.py tests/test_device.py tests/test_store.py -k "cuda or decode or stream or device" \
    2>&1 | tee "$out/gpu-tests.log" | tail -6
fi
if want kernels; then
  timeout 330 python3 bench/bench_backends.py --backends warp-cuda --sizes 256,512 --repeats 5 \
    --json "$out/gpu-kernels.json" 2>&1 | grep -v '^Module' | tee "$out/gpu-kernels.log"
fi
if want data; then
  timeout 100 python3 bench/bench_stream.py --backend warp-cuda --faces 65536 --batch 1024 --grid 512 \
    --channels depth --json "$out/gpu-stream-depth.json" 2>&1 | tee "$out/gpu-stream.log" | tail -12
  timeout 200 python3 bench/bench_store.py --backend warp-cuda --faces 20000 --nets-faces 200000 \
    --codecs lz4,none --dir /tmp/store-bench --json "$out/gpu-store.json" 2>&1 \
    | tee "$out/gpu-store.log" | tail -14
fi
if want dispatch; then
  for grid_faces in "256 6000" "512 4000"; do
    set -- $grid_faces
    timeout 290 python3 bench/bench_dispatch.py --faces "$2" --backend warp-cuda --grids "$1" \
      --pools process --repeats 3 --kernel-only --json "$out/gpu-dispatch-steady-$1.json" 2>&1 \
      | grep -v '^Module' | tee "$out/gpu-dispatch-steady-$1.log" | tail -10
  done
fi
