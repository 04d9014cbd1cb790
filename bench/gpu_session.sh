#!/usr/bin/env bash
# The GPU session's runs on the lent machine, after the wheels (bench/pack_device_wheels.sh, or
# ../shared/tools/device-wheels.sh: runs 1..N-1 copy their part; run N `source .whlN/install.sh`). Writes logs and JSON into
# $GPU_OUT (default /tmp/gpu-out) and, where the device tool's $OUT is set, packs them into one
# $OUT/gpu-<parts>.tar.gz (the tool brings back at most 8 files). Parts (no argument: all; or a quoted list, "card variants kernels"):
#   card      the card's name, driver, memory and clocks
#   tests     the Warp CUDA tests (backends, kernels, device maps, store decoding)
#   variants  the depth product by v8 tiles, Warp tile_matmul and cuBLAS beside the write floor
#   opencl    the backend benchmark on NVIDIA's OpenCL platform, Warp CUDA in the same run
#   fits      the fit kernels alone (bbox and canonical, 4 x 4 bicubic: v11 fit_shared32 beside
#             the float64 v3 and v11 at two faces a thread; the staged v9 beside v3), checked
#   modes     bb.fit end to end in its modes (issue 17: GCV and cv beside the fixed smoothness)
#   coupled   the coupled fit (canonical: one operator on the device; the patch fit is in kernels)
#             at 4 x 4, and at 8 x 8 (the canonical default) and 10 x 10 with the bending
#             penalty, depth 512^2 beside it
#   kernels   the backend benchmark: every Warp evaluation kernel (v10, v9, v4, v3) beside the
#             default, side by side, with each
#             figure's share of the write floor (bench/NOTES-warp.md)
#   data      bb.stream vs device-resident evaluate (and the zero-copy DLPack check), the Zarr
#             store vs per-face EXR zip and nets only beside dd (its halves: stream, store)
#   dispatch  the dispatcher end to end vs the encode ceiling, steady-state, medians of 3
#   ray       the Ray engine beside the local engine, EXR and the store at 256^2 (needs Ray installed)
#   render    rendered bbox maps (--param bbox --base canonical) beside the canonical UV map
set -uo pipefail
parts=" ${1:-all} "
out=${GPU_OUT:-/tmp/gpu-out}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
want() { pack; [[ $parts == " all " || $parts == *" $1 "* ]]; }
pack() {  # what is there so far into $OUT (also when a later part outruns the call's limit)
  if [[ -n ${OUT:-} ]]; then tar -C "$out" -czf "$OUT/gpu-$(echo ${parts} | tr ' ' '-').tar.gz" .; fi
}
if want card || want tests; then
  nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.max.sm --format=csv | tee "$out/card.txt"
  nproc | sed 's/^/cores: /' | tee -a "$out/card.txt"
fi
if want variants; then
  timeout ${VARIANTS_S:-150} python3 bench/gpu_depth_variants.py --json "$out/gpu-depth-variants.json" 2>&1 \
    | grep -v '^Module' | tee "$out/gpu-depth-variants.log"
fi
if want tests; then
  # TESTS_FILES / TESTS_K narrow them (e.g. TESTS_K="cuda and shared_fit")
  BEZIER_BATCH_BACKENDS=warp-cuda,opencl:NVIDIA timeout ${TESTS_S:-240} python3 -m pytest -q \
    -p no:cacheprovider ${TESTS_FILES:-tests/test_backends.py tests/test_warp.py \
    tests/test_device.py tests/test_fidelity.py tests/test_store.py} -k "${TESTS_K:-cuda or NVIDIA}" \
    2>&1 | tee "$out/gpu-tests.log" | tail -15
fi
if want kernels; then
  timeout ${KERNELS_S:-300} python3 bench/bench_backends.py --backends warp-cuda --sizes 256,512 --repeats 3 \
    --json "$out/gpu-kernels.json" 2>&1 | grep -v '^Module' | tee "$out/gpu-kernels.log"
fi
if want render; then
  timeout ${RENDER_S:-90} python3 bench/bench_render.py --backends warp-cuda --faces 256 --sizes 256,512 \
    --json "$out/gpu-render.json" 2>&1 | grep -v '^Module' | tee "$out/gpu-render.log"
fi
if want data || want stream; then
  timeout ${STREAM_S:-100} python3 bench/bench_stream.py --backend warp-cuda --faces 32768 --batch 1024 --grid 512 \
    --channels depth --json "$out/gpu-stream-depth.json" 2>&1 | tee "$out/gpu-stream.log" | tail -12
fi
if want data || want store; then
  timeout ${STORE_S:-200} python3 bench/bench_store.py --backend warp-cuda --faces 20000 --nets-faces 200000 \
    --codecs lz4,none --dir /tmp/store-bench --json "$out/gpu-store.json" 2>&1 \
    | tee "$out/gpu-store.log" | tail -14
fi
if want opencl; then
  timeout 250 python3 bench/bench_backends.py --backends warp-cuda,opencl:NVIDIA --sizes 256,512 \
    --repeats 3 --json "$out/gpu-opencl.json" 2>&1 | grep -v '^Module' | tee "$out/gpu-opencl.log"
fi
if want fits; then
  timeout ${FITS_S:-150} python3 bench/bench_backends.py --backends warp-cuda --sizes "" --repeats 5 \
    --json "$out/gpu-fits.json" 2>&1 | grep -v '^Module' | tee "$out/gpu-fits.log"
fi
if want modes; then
  timeout ${MODES_S:-200} python3 bench/bench_fit_modes.py --backends warp-cuda --faces 20000 \
    --json "$out/gpu-fit-modes.json" 2>&1 | grep -v '^Module' | tee "$out/gpu-fit-modes.log"
fi
if want coupled; then
  timeout 100 python3 bench/bench_backends.py --backends warp-cuda --fit coupled --params canonical \
    --sizes "" --no-check --json "$out/gpu-fit-coupled.json" 2>&1 | grep -v '^Module' \
    | tee "$out/gpu-fit-coupled.log"
  for n in ${COUPLED_PATCHES:-8 10}; do  # 8 x 8 and the canonical default, 10 x 10: bending, depth 512^2
    timeout 100 python3 bench/bench_backends.py --backends warp-cuda --fit coupled --params canonical \
      --patches $n --penalty bending --sizes 512 --no-check --json "$out/gpu-fit-coupled-bending-$n.json" \
      2>&1 | grep -v '^Module' | tee "$out/gpu-fit-coupled-bending-$n.log"
  done
fi
if want ray; then
  timeout ${RAY_S:-240} python3 bench/bench_ray.py --backend warp-cuda --faces 6000 --grid 256 --outputs exr \
    --actors 1 --json "$out/gpu-ray.json" 2>&1 | grep -v '^Module' | tee "$out/gpu-ray.log"
  pack
  timeout ${RAY_S:-240} python3 bench/bench_ray.py --backend warp-cuda --faces 6000 --grid 256 --outputs zarr \
    --shard-faces 1024 --actors 1 --json "$out/gpu-ray-zarr.json" 2>&1 | grep -v '^Module' \
    | tee "$out/gpu-ray-zarr.log"
fi
if want dispatch; then
  for grid_faces in "256 6000" "512 4000"; do
    set -- $grid_faces
    timeout 290 python3 bench/bench_dispatch.py --faces "$2" --backend warp-cuda --grids "$1" \
      --pools process --repeats 3 --kernel-only --json "$out/gpu-dispatch-steady-$1.json" 2>&1 \
      | grep -v '^Module' | tee "$out/gpu-dispatch-steady-$1.log" | tail -10
  done
fi
pack
