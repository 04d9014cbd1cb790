"""Throughput of every available backend, with the NumPy reference in the same run.

Prints a short table and writes JSON (``--json``, default bench/results/<card-or-host>.json):

- fit faces/s with a per-face (bbox) and a shared (canonical) parameterisation; on Warp the
  other kernels beside the default, same run: for bbox the staged v9 (``fitting = "staged"``)
  and v12 (``fitting = "transposed"``: v3 on (L, F) inputs) beside v3 (``fit_patches``);
  for canonical the float64 v3 (``shared_fit = "float64"``, ``fit_shared``) and v11 at two
  faces a thread (``shared_per_thread = 2``) beside v11 (on GPUs: ``fit_shared32``, float32
  on transposed points; on the CPU one BLAS GEMM);
- evaluate samples/s and faces/s on H x W grids: depth, depth + mask and all channels, each
  beside its share of the write floor (bytes written / the copy rate of the same run); on
  GPUs every Warp kernel (EVALUATIONS: v10 and v9 for depth alone, v4 tiles, v3 grid) beside
  the default ("auto"), same run;
- for Warp backends, device-resident times (inputs already on the device, outputs left there)
  beside the host round trip (NumPy in, NumPy out); the device's copy bandwidth (bytes read +
  written / time of a large device-to-device copy) as the roofline;
- ``check``: each backend's largest error against the reference (relative to the channel's
  range), on fresh faces, before anything is timed.

    python3 bench/bench_backends.py --quick
    python3 bench/bench_backends.py --fit coupled --backends warp-cuda,numpy --sizes 256
    python3 bench/bench_backends.py --backends warp-cuda,numpy,opencl:NVIDIA --sizes 512
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import bezier_batch as bb  # noqa: E402
from bezier_batch import params, reference  # noqa: E402
from bezier_batch.config import HOST_CHANNELS  # noqa: E402
from bezier_batch.synth import synthetic_faces  # noqa: E402

ALL = tuple(c for c in bb.CHANNELS if c not in HOST_CHANNELS)  # what backends evaluate
#: channel sets of the dense-grid figures: depth, the dispatcher's depth + mask, all
DENSE = (("depth", ("depth",)), ("depth_mask", ("depth", "mask")), ("all", ALL))
COUPLED_HOST_FACES = 2048  # faces of a per-face coupled fit (float64 solves on the host)
BASE_FACES = 1024  # distinct synthetic faces; larger batches repeat them
HOST_FACES = 65536  # faces of a host round-trip fit


def available_backends() -> list[str]:
    names = ["numpy"]
    for name in ("warp-cpu", "warp-cuda"):
        try:
            names.append(bb.get_backend(name).name)
        except bb.BackendUnavailable:
            pass
    try:
        from bezier_batch.backends import opencl_backend

        names += list(opencl_backend.device_names())
    except Exception:  # noqa: BLE001 (no OpenCL runtime, no driver, no module: skip it)
        pass
    return names


def is_gpu(backend) -> bool:
    """A CUDA device through Warp, or an OpenCL device of GPU type."""
    device = getattr(backend, "device", None)
    if getattr(device, "is_cuda", False):
        return True
    kind = getattr(device, "type", None)  # pyopencl device_type bit field
    return kind is not None and bool(kind & 4)  # cl.device_type.GPU


def sync(backend) -> None:
    if hasattr(backend, "wp"):
        backend.wp.synchronize_device(backend.device)
    elif hasattr(backend, "queue"):
        backend.queue.finish()


def median_time(fn, backend, repeats: int) -> float:
    """Median wall time of fn() after one warm-up call (none for the reference), synchronising
    the device around each call."""
    if backend.name != "numpy":
        fn()
    times = []
    for _ in range(repeats):
        sync(backend)
        start = time.perf_counter()
        fn()
        sync(backend)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def prepared(count: int, config: bb.FitConfig, seed: int = 0):
    """uv and points of ``count`` faces (BASE_FACES distinct ones, repeated)."""
    base = synthetic_faces(min(count, BASE_FACES), seed=seed)
    points, _, _ = params.prepare(base, config.normalise)
    uv = params.parameterise(points, config)
    reps = -(-count // len(base))
    points = np.tile(points, (reps, 1, 1))[:count]
    if uv.ndim == 3:
        uv = np.tile(uv, (reps, 1, 1))[:count]
    return uv, points, params.outline(uv)


def copy_bandwidth(backend) -> dict:
    """Bytes read + written per second of a large copy on the backend's device."""
    if hasattr(backend, "wp") and is_gpu(backend):
        wp = backend.wp
        size = 1 << 30
        src = wp.empty(size // 4, dtype=float, device=backend.device)
        dst = wp.empty_like(src)
        seconds = median_time(lambda: wp.copy(dst, src), backend, 10)
        return {"what": "wp.copy device to device, 1 GiB", "bytes_per_s": 2 * size / seconds}
    src = np.ones(1 << 27, np.float32)
    dst = np.empty_like(src)
    seconds = median_time(lambda: np.copyto(dst, src), backend, 5)
    return {"what": "np.copyto host, 512 MiB", "bytes_per_s": 2 * src.nbytes / seconds}


def check(backend, real_face) -> dict:
    """Largest error against the reference: fit + evaluate, and evaluating given nets."""
    faces = np.concatenate([synthetic_faces(3, seed=int(time.time()) % 100000), real_face[None]])
    out = {}
    grid = bb.GridSpec(96, 80)
    for param in ("bbox", "canonical"):
        config = bb.FitConfig(param=param)
        want = bb.fit(faces, config, backend="numpy")
        got = bb.fit(faces, config, backend=backend)
        truth = reference.evaluate(want.nets, grid, ALL)
        inside = truth[..., 7] > 0
        for label, nets in (("fit", got.nets), ("given_nets", want.nets)):
            maps = backend.evaluate(nets, grid, ALL)
            span = np.ptp(truth[..., :4], axis=(1, 2), keepdims=True)
            out[f"{param}_{label}_position_rel"] = float(
                (np.abs(maps[..., :4] - truth[..., :4]) / span).max()
            )
            out[f"{param}_{label}_normal_abs"] = float(
                np.abs(maps[..., 4:7] - truth[..., 4:7]).max(-1)[inside].max()
            )
            out[f"{param}_{label}_mask_pixels_differ"] = int((maps[..., 7] != truth[..., 7]).sum())
            depth = backend.evaluate(nets, grid, ("depth",))  # depth alone: its own kernel
            out[f"{param}_{label}_depth_rel"] = float(
                (np.abs(depth[..., 0] - truth[..., 0]) / span[..., 0]).max()
            )
        out[f"{param}_rmse_rel"] = float(np.abs(got.rmse - want.rmse).max() / want.rmse.max())
    return out


def bench_fit(
    backend,
    name: str,
    faces: int,
    repeats: int,
    fit: str = "patch",
    params=("bbox", "canonical"),
    layout: dict | None = None,
) -> dict:
    """Fit rates per parameterisation. ``fit="coupled"``: a shared (canonical) uv is one
    linear map applied on the device (``device_faces_per_s``); per-face (bbox) systems are
    float64 solves on the host, timed on at most COUPLED_HOST_FACES faces. ``layout``: FitConfig
    fields such as ``patches`` and ``penalty`` (default: the config's own, 8 x 8 for
    canonical)."""
    results = {}
    for param in params:
        config = bb.FitConfig(param=param, fit=fit, smoothness=1e-4, **(layout or {}))
        uv, points, _ = prepared(faces, config)
        few = min(faces, HOST_FACES)  # the host round trip converts float64 on the host
        if fit == "coupled" and param == "bbox":
            few = min(few, COUPLED_HOST_FACES)
        row = {"faces": faces, "host_faces": few}
        uv_few = uv if uv.ndim == 2 else uv[:few]
        host = median_time(lambda: backend.fit(uv_few, points[:few], config), backend, repeats)  # noqa: B023
        row["host_faces_per_s"] = few / host
        if hasattr(backend, "fit_arrays") and not (fit == "coupled" and param == "bbox"):
            wp = backend.wp
            points_dev = backend.to_device(points, wp.vec3)
            if param == "bbox":
                uv_dev = backend.to_device(uv, wp.vec2)
                weights_dev = backend.to_device(np.ones(uv.shape[:2]), float)

                def run():
                    backend.fit_arrays(uv_dev, points_dev, config, weights_dev)  # noqa: B023
            else:
                shared = backend.shared_operator(uv, np.ones(len(uv)), config)

                def run():
                    backend.fit_shared_arrays(shared, points_dev, config)  # noqa: B023

            row["device_faces_per_s"] = faces / median_time(run, backend, repeats)
            # the other kernels beside the default, same run, same buffers: per face the staged
            # v9 and v12; shared the float64 v3 (``fit_shared``) and v11 at two faces a thread
            variants = FIT_VARIANTS["bbox" if param == "bbox" else "shared"]
            for label, knobs in variants.items():
                if not all(hasattr(backend, knob) for knob in knobs):
                    continue
                before = {knob: getattr(backend, knob) for knob in knobs}
                for knob, value in knobs.items():
                    setattr(backend, knob, value)
                try:
                    rate = faces / median_time(run, backend, repeats)
                    row.setdefault("device_faces_per_s_kernels", {})[label] = rate
                finally:
                    for knob, value in before.items():
                        setattr(backend, knob, value)
        results[param] = row
    return results


#: the Warp fit kernels timed beside the default: label -> WarpBackend attributes
FIT_VARIANTS = {
    "bbox": {"v9": {"fitting": "staged"}, "v12": {"fitting": "transposed"}},
    "shared": {
        "v3": {"shared_fit": "float64"},
        "v11x2": {"shared_fit": "float32", "shared_per_thread": 2},
    },
}
#: the Warp dense-grid kernels timed beside the default: column -> ``WarpBackend.evaluation``
EVALUATIONS = {"v10": "split", "v9": "product", "v4": "tiles", "v3": "grid"}


def bench_evaluate(
    backend,
    name: str,
    faces: int,
    sizes,
    repeats: int,
    copy_rate: float,
    patches: int = 4,
) -> dict:
    """Evaluate rates of DENSE channel sets; ``copy_rate`` (bytes read + written / s of the
    device's copy) makes the write floor, faces/s = copy_rate / bytes written a face.
    ``patches``: the layout's side."""
    layout = {"patches": patches}
    config = bb.FitConfig(param="canonical", fit="patch", smoothness=1e-4, **layout)
    uv, points, outline = prepared(faces, config)
    nets = backend.fit(uv, points, config)
    nets = bb.ControlNets(config, nets.nets, nets.counts, nets.cond, outline)
    results = {}
    for size in sizes:
        grid = bb.GridSpec(size)
        for label, channels in DENSE:
            width = reference.channel_width(channels)
            # keep one output within ~2 GiB
            count = int(max(1, min(faces, (2 << 30) // (size * size * width * 4))))
            part = bb.ControlNets(
                config, nets.nets[:count], nets.counts[:count], nets.cond[:count], outline
            )
            row = {"faces": count, "bytes_per_face": size * size * width * 4}
            host = median_time(lambda: backend.evaluate(part, grid, channels), backend, repeats)  # noqa: B023
            row["host_faces_per_s"] = count / host
            if hasattr(backend, "evaluate_arrays"):
                device_nets = backend.device_nets(nets)
                sub = type(device_nets)(device_nets.nets[:count], None, None)
                outline_dev = backend.to_device(outline, backend.wp.vec2)
                out = backend.evaluate_arrays(sub, config, grid, channels, outline_dev)

                def run():
                    backend.evaluate_arrays(sub, config, grid, channels, outline_dev, out)  # noqa: B023

                row["device_faces_per_s"] = count / median_time(run, backend, repeats)
            elif hasattr(backend, "evaluate_device"):  # OpenCL: the maps stay on the device

                def run():
                    backend.evaluate_device(part, grid, channels)  # noqa: B023

                row["device_faces_per_s"] = count / median_time(run, backend, repeats)
            cpu_warp = hasattr(backend, "wp") and not is_gpu(backend)  # its depth is BLAS in both
            if "device_faces_per_s" in row and hasattr(backend, "evaluation") and not cpu_warp:
                # every kernel beside the default ("auto"), same run and buffers
                for version, path in EVALUATIONS.items():
                    if version in ("v9", "v10") and channels != ("depth",):
                        continue
                    backend.evaluation = path
                    try:
                        rate = count / median_time(run, backend, repeats)  # noqa: B023
                        row[f"device_faces_per_s_{version}"] = rate
                    finally:
                        backend.evaluation = "auto"
            best = row.get("device_faces_per_s", row["host_faces_per_s"])
            row["samples_per_s"] = best * size * size
            # roofline: the share of the write floor (bytes written / the copy rate measured)
            keys = ["device_faces_per_s", *(f"device_faces_per_s_{v}" for v in EVALUATIONS)]
            for key in (*keys, "host_faces_per_s"):
                if key in row:
                    share = row[key] * row["bytes_per_face"] / copy_rate
                    row[key.replace("faces_per_s", "floor_share")] = share
            results[f"{label}_{size}"] = row
    return results


def cpu_ratio(backends: dict, faces: int, repeats: int) -> dict | None:
    """warp-cpu vs numpy: fit (bbox) + evaluate (depth) of ``faces`` faces at 256^2, host API."""
    if "numpy" not in backends or "warp-cpu" not in backends:
        return None
    config = bb.FitConfig()
    uv, points, outline = prepared(faces, config, seed=1)
    grid = bb.GridSpec(256)
    seconds = {}
    for name in ("numpy", "warp-cpu"):
        backend = backends[name]

        def run():
            nets = backend.fit(uv, points, config)  # noqa: B023
            backend.evaluate(nets, grid, ("depth",))  # noqa: B023

        seconds[name] = median_time(run, backend, repeats)
    return {
        "faces": faces,
        "grid": 256,
        "seconds": seconds,
        "speedup": seconds["numpy"] / seconds["warp-cpu"],
    }


def default_json() -> Path:
    label = platform.node() or "host"
    try:
        from bezier_batch.backends.warp_backend import _warp

        wp = _warp()
        if wp.is_cuda_available():
            label = wp.get_cuda_device(0).name
    except bb.BackendUnavailable:
        pass
    safe = "".join(ch if ch.isalnum() or ch in "-_." else "-" for ch in label.lower())
    return Path(__file__).resolve().parent / "results" / f"{safe}.json"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--backends", help="comma-separated names (default: all available)")
    parser.add_argument("--faces", type=int, help="faces per batch (default: 100 CPU, 262144 GPU)")
    parser.add_argument(
        "--sizes", default="256,512,1024", help="grid sides, comma-separated ('' : no evaluation)"
    )
    parser.add_argument(
        "--params", default="bbox,canonical", help="parameterisations of the fit, comma-separated"
    )
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--quick", action="store_true", help="small batches, 256 only, 3 repeats")
    parser.add_argument("--no-check", action="store_true", help="skip the accuracy check")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument(
        "--fit",
        choices=("patch", "coupled"),
        default="patch",
        help="the fit to time (FitConfig.fit; default patch)",
    )
    parser.add_argument(
        "--patches",
        type=int,
        default=4,
        help="patches a side of the layout (default 4: the figures' 4 x 4 bicubic, for both "
        "parameterisations)",
    )
    parser.add_argument(
        "--penalty",
        choices=("differences", "bending"),
        help="what the smoothness weighs (FitConfig.penalty, default differences; bending "
        "needs --fit coupled)",
    )
    args = parser.parse_args(argv)
    layout = {"patches": args.patches, "penalty": args.penalty or "differences"}
    names = args.backends.split(",") if args.backends else available_backends()
    sizes = [256] if args.quick else [int(s) for s in args.sizes.split(",") if s]
    repeats = 3 if args.quick else args.repeats
    real_face = bb.sample_faces()["astronaut"]
    report = {"host": platform.node(), "python": platform.python_version(), "backends": {}}
    backends = {}
    for name in names:
        try:
            backends[name] = bb.get_backend(name)
        except bb.BackendUnavailable as exc:
            print(f"skip {name}: {exc}")
    for name, backend in backends.items():
        gpu = is_gpu(backend)
        fit_faces = args.faces or (262144 if gpu else 100)
        eval_faces = args.faces or (4096 if gpu else 100)
        if name == "numpy":  # the reference is slow and steady: a few faces give its rate
            fit_faces, eval_faces = 100, 4
        if args.quick:
            fit_faces, eval_faces = min(fit_faces, 16384 if gpu else 100), min(eval_faces, 16)
        entry = {"name": backend.name, "copy": copy_bandwidth(backend)}
        if hasattr(backend, "device"):
            entry["device"] = str(getattr(backend.device, "name", backend.device))
        if not args.no_check and name != "numpy":
            entry["check"] = check(backend, real_face)
        slow = 1 if name == "numpy" else repeats  # the reference is slow and steady: time once
        params = tuple(args.params.split(","))
        entry["fit"] = bench_fit(backend, name, fit_faces, slow, args.fit, params, layout)
        entry["fit_mode"] = args.fit
        entry["layout"] = layout
        copy_rate = entry["copy"]["bytes_per_s"]
        entry["evaluate"] = bench_evaluate(
            backend, name, eval_faces, sizes, slow, copy_rate, args.patches
        )
        report["backends"][name] = entry
        print(f"done {name}", flush=True)
    report["cpu_speedup"] = cpu_ratio(backends, 100, repeats)
    path = args.json or default_json()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=2))
    print_table(report, sizes)
    print(f"wrote {path}")
    return 0


def print_table(report: dict, sizes) -> None:
    def rate(x):
        return "-" if x is None else f"{x / 1e6:9.3f}M" if x >= 1e5 else f"{x:10.1f}"

    def share(x):
        return "" if x is None else f"{100 * x:5.1f}%"

    head = f"{'backend':<16}{'what':<22}{'host faces/s':>14}{'device faces/s':>16}"
    print(
        head
        + f"{'G samples/s':>13}{'of floor':>10}"
        + "".join(f"{v + ' device':>12}{v + ' floor':>10}" for v in EVALUATIONS)
    )
    for name, entry in report["backends"].items():
        print(f"{name:<16}{'copy GB/s':<22}{entry['copy']['bytes_per_s'] / 1e9:>14.1f}")
        for param, row in entry["fit"].items():
            print(
                f"{'':<16}{'fit ' + param:<22}{rate(row['host_faces_per_s']):>14}"
                f"{rate(row.get('device_faces_per_s')):>16}"
                + "".join(
                    f"   {label} {rate(value)}"
                    for label, value in row.get("device_faces_per_s_kernels", {}).items()
                )
            )
        for key, row in entry["evaluate"].items():
            floor = row.get("device_floor_share", row.get("host_floor_share"))
            print(
                f"{'':<16}{'eval ' + key:<22}{rate(row['host_faces_per_s']):>14}"
                f"{rate(row.get('device_faces_per_s')):>16}{row['samples_per_s'] / 1e9:>13.2f}"
                f"{share(floor):>10}"
                + "".join(
                    f"{rate(row.get(f'device_faces_per_s_{v}')):>12}"
                    f"{share(row.get(f'device_floor_share_{v}')):>10}"
                    for v in EVALUATIONS
                )
            )
        for key, value in entry.get("check", {}).items():
            if key.endswith("_rel") or key.endswith("_abs"):
                print(f"{'':<16}{'check ' + key:<38}{value:>10.2e}")
    ratio = report.get("cpu_speedup")
    if ratio:
        print(
            f"warp-cpu vs numpy, fit + evaluate depth of {ratio['faces']} faces at 256^2: "
            f"{ratio['seconds']['numpy']:.3f} s / {ratio['seconds']['warp-cpu']:.4f} s = "
            f"{ratio['speedup']:.1f}x"
        )


if __name__ == "__main__":
    sys.exit(main())
