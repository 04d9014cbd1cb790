"""Where an evaluate call's time goes on a GPU: the rows pass alone, the whole call (v4, v3),
and a bare 16-byte store kernel over the same maps (the write rate this card reaches)."""

import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_backends as bench  # noqa: E402

import bezier_batch as bb  # noqa: E402

backend = bb.get_backend("warp-cuda")
wp = backend.wp


@wp.kernel
def fill(out: wp.array(dtype=wp.vec4)):
    out[wp.tid()] = wp.vec4(1.0)


def median(fn, n=10):
    fn()
    wp.synchronize_device(backend.device)
    times = []
    for _ in range(n):
        start = time.perf_counter()
        fn()
        wp.synchronize_device(backend.device)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


config = bb.FitConfig(param="canonical", patches=4, penalty="differences")
faces = 2048
uv, points, outline = bench.prepared(faces, config)
nets = backend.device_nets(backend.fit(uv, points, config))
grid = bb.GridSpec(512)
kernels = backend.kernels_eval.eval_kernels(3, 3)
tables = backend.grid_tables(config, grid)
outline_dev = backend.to_device(outline, wp.vec2)
for channels in (("depth",), tuple(bb.CHANNELS)):
    out = backend.evaluate_arrays(nets, config, grid, channels, outline_dev)
    lanes = wp.array(ptr=out.ptr, dtype=wp.vec4, shape=out.size // 4, device=backend.device)
    row = {"channels": channels, "bytes": out.size * 4}
    row["fill_s"] = median(lambda lanes=lanes: wp.launch(fill, dim=lanes.shape[0], outputs=[lanes]))
    for path in ("tiles", "grid"):
        backend.evaluation = path
        row[path + "_s"] = median(
            lambda c=channels, o=out: backend.evaluate_arrays(nets, config, grid, c, outline_dev, o)
        )
    backend.evaluation = "auto"
    if channels == ("depth",):
        rows = wp.empty(faces * 512 * 4, dtype=kernels.Coeffs, device=backend.device)
        row["rows_pass_s"] = median(
            lambda rows=rows: wp.launch(
                kernels.blend_rows_depth,
                dim=rows.shape[0],
                inputs=[nets.nets, tables.row_patch, tables.row_v, 4],
                outputs=[rows],
                device=backend.device,
            )
        )
    row["fill_TB_s"] = row["bytes"] / row["fill_s"] / 1e12
    print(row, flush=True)


def event_ms(fn, n=10):
    """Median GPU time of fn()'s launches between two timing events, in ms."""
    fn()
    times = []
    for _ in range(n):
        start, end = wp.Event(enable_timing=True), wp.Event(enable_timing=True)
        wp.record_event(start)
        fn()
        wp.record_event(end)
        wp.synchronize_event(end)
        times.append(wp.get_event_elapsed_time(start, end))
    return statistics.median(times)


channels = ("depth",)
out = backend.evaluate_arrays(nets, config, grid, channels, outline_dev)
rows = wp.empty(faces * 512 * 4, dtype=kernels.Coeffs, device=backend.device)
scratch = {"rows_depth": rows, "rows": None, "drows": None}
crossings, count = backend._crossings(None, tables, 512)
outlines = [crossings.flatten(), count.flatten(), 1]
flat = out.flatten()


def tiles_only():
    backend._launch_tiles(
        backend.kernels_eval.tiles_kernels()[1, 1],
        (faces, 64, 128),
        scratch,
        faces * 512 * 16,
        tables,
        outlines,
        [0, 512, 512, 16, crossings.shape[2], 1],
        [0, -1, -1, -1],
        flat,
    )


report = {"tiles_kernel_ms": event_ms(tiles_only)}
for path in ("tiles", "grid"):
    backend.evaluation = path
    report[path + "_call_event_ms"] = event_ms(
        lambda: backend.evaluate_arrays(nets, config, grid, channels, outline_dev, out)
    )
    report[path + "_call_wall_ms"] = 1e3 * median(
        lambda: backend.evaluate_arrays(nets, config, grid, channels, outline_dev, out)
    )
backend.evaluation = "auto"
print(report, flush=True)
