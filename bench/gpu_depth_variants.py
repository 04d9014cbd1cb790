"""The depth product S = R U (issue 14 item 1) by several kernels, side by side in one run.

R (F x H, kc) row coefficients (what ``blend_rows_depth`` writes), U (kc, W) the dense column
table, S (F x H, W) float32 depth maps. Device-resident, medians of ``--repeats`` by CUDA
events; each variant's largest error against a float64 product of the same R and U, and its
share of the write floor (the bytes of S over the time of a bare 16-byte store kernel over S,
same run). Variants:

- ``v8 tiles bN``: ``evaluate_tiles_1_1`` (today's dense kernel), block_dim N;
- ``tile MxN bB``: the backend's ``multiply_rows`` (v10, ``evaluation="split"``) at tile
  M x N: ``tile_load`` R (M x kc) and U (kc x N), ``tile_matmul`` in FP32, ``tile_store``,
  block_dim B (the backend's: 64 x 64 b128);
- ``fused MxN bB``: the backend's ``evaluate_product`` at tile M x N (the rows pass inside
  the same kernel: R's tile = V's tile (M x kc) times the face's dense net Z_f (kc x kc), then
  times U's tile; nothing but the maps written), block_dim B (the backend's: 32 x 64 b128);
- ``torch``: cuBLAS SGEMM through torch.matmul with TF32 off (the library's bound);
- ``fill``: a vec4 store kernel over S (the write floor).

    python3 bench/gpu_depth_variants.py --device cpu --faces 4 --grid 64   # smoke test
    python3 bench/gpu_depth_variants.py --json bench/results/h100-depth-variants.json
"""

import argparse
import json
import statistics
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import warp as wp  # noqa: E402

from kernels import warp_eval  # noqa: E402

parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
parser.add_argument("--device", default="cuda:0")
parser.add_argument("--faces", type=int, default=2048)
parser.add_argument("--grid", type=int, default=512)
parser.add_argument("--kc", type=int, default=16)
parser.add_argument("--repeats", type=int, default=10)
parser.add_argument("--json")
args = parser.parse_args()

wp.config.quiet = True
wp.init()
device = wp.get_device(args.device)
F, H, W, KC = args.faces, args.grid, args.grid, args.kc
rng = np.random.default_rng(0)
V_host = rng.random((H, KC)).astype(np.float32)  # dense row table
Z_host = rng.standard_normal((F, KC, KC)).astype(np.float32)  # the faces' dense z nets
R_host = np.matmul(V_host, Z_host).reshape(F * H, KC)  # what the rows pass writes
U_host = rng.random((KC, W)).astype(np.float32)
R = wp.array(R_host, dtype=float, device=device)
V = wp.array(V_host, dtype=float, device=device)
Z = wp.array(Z_host, dtype=float, device=device)
U = wp.array(U_host, dtype=float, device=device)
S = wp.empty((F * H, W), dtype=float, device=device)
lanes = wp.array(ptr=S.ptr, dtype=wp.vec4, shape=S.size // 4, device=device)
sample = rng.choice(F * H, size=min(F * H, 4096), replace=False)
face, row = np.divmod(sample, H)
R_exact = np.einsum("sk,skl->sl", V_host[row].astype(np.float64), Z_host[face].astype(np.float64))
exact = R_exact @ U_host.astype(np.float64)
scale = np.abs(exact).max()


@wp.kernel
def fill(out: wp.array(dtype=wp.vec4)):
    out[wp.tid()] = wp.vec4(1.0)


def timed(launch, n=args.repeats) -> float:
    """Median seconds of launch() (CUDA events on GPUs, wall time on the CPU)."""
    launch()
    wp.synchronize_device(device)
    times = []
    for _ in range(n):
        if device.is_cuda:
            start, end = wp.Event(enable_timing=True), wp.Event(enable_timing=True)
            wp.record_event(start)
            launch()
            wp.record_event(end)
            wp.synchronize_event(end)
            times.append(wp.get_event_elapsed_time(start, end) / 1e3)
        else:
            import time

            t0 = time.perf_counter()
            launch()
            wp.synchronize_device(device)
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


def error() -> float:
    got = S.numpy()[sample].astype(np.float64)
    return float(np.abs(got - exact).max() / scale)


rows_out = []


def record(name, seconds, checked=True):
    err = error() if checked else float("nan")
    row = {"variant": name, "s": seconds, "faces_per_s": F / seconds, "err": err}
    rows_out.append(row)
    floor = rows_out[0]["s"] if rows_out and rows_out[0]["variant"] == "fill" else None
    share = f"{floor / seconds:5.0%}" if floor else "  -  "
    print(
        f"{name:<22} {F / seconds / 1e6:8.3f} M faces/s  floor share {share}  err {err:.1e}",
        flush=True,
    )


print(f"{device} faces {F} grid {H}x{W} kc {KC}: {S.size * 4 / 2**30:.2f} GiB of maps", flush=True)
record(
    "fill",
    timed(lambda: wp.launch(fill, dim=lanes.shape[0], outputs=[lanes], device=device)),
    checked=False,
)

tiles = warp_eval.tiles_kernels()[1, warp_eval.WIDE["one"]]
groups = W // 4
col4 = wp.array(ptr=U.ptr, dtype=wp.vec4, shape=KC * groups, device=device)
dummy4 = wp.zeros(groups, dtype=wp.vec4, device=device)
dummy = wp.zeros(max(H, 1), dtype=float, device=device)
counts = wp.zeros(H, dtype=wp.int32, device=device)
spans = wp.array(np.tile([0, KC], (groups, 1)).astype(np.int32), dtype=wp.vec2i, device=device)
ROWS = warp_eval.TILE_ROWS[1]
for block in (256, 128):

    def launch_v8(block=block):
        wp.launch(
            tiles,
            dim=(F, -(-H // ROWS), groups),
            inputs=[
                R.flatten(),
                None,
                None,
                col4,
                dummy4,
                dummy4,
                dummy4,
                spans,
                dummy,
                dummy,
                counts,
                1,
                0,
                H,
                W,
                KC,
                1,
                1,
                0,
                -1,
                -1,
                -1,
            ],
            outputs=[S.flatten(), lanes],
            block_dim=block,
            device=device,
        )

    S.zero_()
    record(f"v8 tiles b{block}", timed(launch_v8))


def record_tiled(name: str, kernel, dim, inputs, block: int, out=S) -> None:
    """Time one tile-kernel variant into S (``out``: S or a view of it); a shape this Warp
    cannot build is said, not fatal."""
    S.zero_()

    def launch():
        wp.launch_tiled(
            kernel, dim=dim, inputs=inputs, outputs=[out], block_dim=block, device=device
        )

    try:
        record(name, timed(launch))
    except Exception as exc:  # a tile shape this Warp cannot build: say so, go on
        print(f"{name}: {type(exc).__name__}: {exc}", flush=True)


for tm, tn, block in ((32, 64, 128), (64, 64, 128), (16, 128, 128), (128, 64, 256)):
    if (F * H) % tm == 0 and W % tn == 0:
        dim = ((F * H) // tm, W // tn)
        kernel = warp_eval.rows_product_kernel(KC, tm, tn)  # the backend's v10, any tile
        record_tiled(f"tile {tm}x{tn} b{block}", kernel, dim, [R, U], block)

for tm, tn, block in ((32, 64, 128), (64, 64, 128), (16, 128, 128), (32, 128, 256)):
    if H % tm == 0 and W % tn == 0:
        kernel = warp_eval.product_kernel(KC, KC, tm, tn)  # the backend's, any tile shape
        dim, maps = (F, H // tm, W // tn), S.reshape((F, H, W))
        record_tiled(f"fused {tm}x{tn} b{block}", kernel, dim, [V, Z, U], block, maps)

if device.is_cuda:
    try:
        import torch

        torch.backends.cuda.matmul.allow_tf32 = False
        r_t, u_t, s_t = (torch.from_dlpack(a) for a in (R, U, S))
        S.zero_()
        record("torch (cuBLAS FP32)", timed(lambda: torch.matmul(r_t, u_t, out=s_t)))
    except ImportError:
        print("torch: not installed", flush=True)

if args.json:
    Path(args.json).write_text(
        json.dumps(
            {
                "device": str(device),
                "name": device.name,
                "faces": F,
                "grid": H,
                "kc": KC,
                "rows": rows_out,
            },
            indent=1,
        )
    )
