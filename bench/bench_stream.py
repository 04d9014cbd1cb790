"""``bb.stream`` against the device-resident evaluate rate, and the zero-copy DLPack check.

Rates, faces/s, the same fitted faces, ``--batch`` faces a batch, medians of ``--repeats``:

- ``evaluate``: ``FitResult.evaluate(grid, channels, device=True)`` batch after batch, nets
  already on the device, maps left there (one C-contiguous array per channel);
- ``interleaved``: the backend's single evaluation of all channels into one (F, H, W, C)
  array (Warp's ``evaluate_arrays``), what the per-channel arrays cost beside it;
- ``stream nets``: ``bb.stream`` over a store's nets (an in-memory store, or ``--store`` a
  real one): read, upload, evaluate on the device thread, handed to a consumer that takes each
  batch and drops it; the issue's target is ``stream nets`` >= 0.5 x ``evaluate``;
- ``stream fit``: ``bb.stream`` over an (F, 468, 3) landmarks array: fit + evaluate.

``zero_copy``: ``torch.from_dlpack``, ``jax.dlpack.from_dlpack``, ``cupy.from_dlpack`` (CUDA)
and ``numpy.from_dlpack`` (CPU) of each channel's array share its data pointer
(``tensor.data_ptr() == warp_array.ptr``); on CUDA also ``torch.as_tensor`` through the CUDA
array interface.

    python3 bench/bench_stream.py --backend warp-cpu --faces 64 --batch 16   # smoke test
    python3 bench/bench_stream.py --backend warp-cuda --json bench/results/h100-stream.json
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
from bezier_batch.reference import ControlNets  # noqa: E402
from bezier_batch.synth import synthetic_faces  # noqa: E402

BASE_FACES = 1024  # distinct synthetic faces; more faces repeat them
TARGET = 0.5  # stream nets / evaluate


class MemoryStore:
    """The store interface that ``bb.stream`` reads, over nets held in memory."""

    def __init__(self, result: bb.FitResult):
        self.ids, self.config, self._nets = result.ids, result.config, result.nets
        self.status = np.ones(len(result), np.uint8)

    def __len__(self) -> int:
        return len(self.ids)

    def nets(self, sel) -> ControlNets:
        n = self._nets
        outline = n.outline if len(n.outline) == 1 else n.outline[sel]
        return ControlNets(n.config, n.nets[sel], n.counts[sel], n.cond[sel], outline)


def median_seconds(fn, repeats: int) -> float:
    """Median wall time of fn() after one warm-up call (fn synchronises the device itself)."""
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def sync(backend) -> None:
    if hasattr(backend, "wp"):
        backend.wp.synchronize_device(backend.device)


def batches_of(nets: ControlNets, batch: int) -> list[ControlNets]:
    """``nets`` cut into batches of ``batch`` faces (views: each keeps its device copy)."""
    parts = []
    for lo in range(0, nets.faces, batch):
        sl = slice(lo, lo + batch)
        outline = nets.outline if len(nets.outline) == 1 else nets.outline[sl]
        parts.append(
            ControlNets(nets.config, nets.nets[sl], nets.counts[sl], nets.cond[sl], outline)
        )
    return parts


def zero_copy(backend, nets: ControlNets, grid: bb.GridSpec, channels: tuple[str, ...]) -> dict:
    """Per library: do its DLPack imports of the device maps share their memory?"""
    maps = backend.device_maps(nets, grid, channels)
    pointer = {name: getattr(a, "ptr", None) for name, a in maps.items()}
    for name, a in maps.items():
        pointer[name] = pointer[name] or a.__array_interface__["data"][0]  # NumPy arrays
    checks = {}
    try:
        import torch

        tensors = {name: torch.from_dlpack(a) for name, a in maps.items()}
        checks["torch"] = {
            "shares_pointer": all(t.data_ptr() == pointer[n] for n, t in tensors.items()),
            "device": str(next(iter(tensors.values())).device),
        }
        if hasattr(next(iter(maps.values())), "__cuda_array_interface__"):  # no stream wait
            cai = {n: torch.as_tensor(a, device=tensors[n].device) for n, a in maps.items()}
            shared = all(t.data_ptr() == pointer[n] for n, t in cai.items())
            checks["torch_cuda_array_interface"] = {"shares_pointer": shared}
    except ImportError:
        checks["torch"] = "not installed"
    try:
        import jax

        shared = all(
            jax.dlpack.from_dlpack(a).unsafe_buffer_pointer() == pointer[n] for n, a in maps.items()
        )
        checks["jax"] = {"shares_pointer": shared, "device": str(jax.devices()[0])}
    except ImportError:
        checks["jax"] = "not installed"
    except Exception as exc:  # noqa: BLE001 (a JAX without this device: say so, go on)
        checks["jax"] = f"failed: {type(exc).__name__}: {str(exc)[:120]}"
    if getattr(getattr(backend, "device", None), "is_cuda", False):
        try:
            import cupy

            shared = all(cupy.from_dlpack(a).data.ptr == pointer[n] for n, a in maps.items())
            checks["cupy"] = {"shares_pointer": shared}
        except ImportError:
            checks["cupy"] = "not installed"
    else:
        shared = all(np.from_dlpack(a).ctypes.data == pointer[n] for n, a in maps.items())
        checks["numpy"] = {"shares_pointer": shared}
    return checks


def run(args) -> dict:
    backend = bb.get_backend(args.backend)
    grid, channels = bb.GridSpec(args.grid), bb.parse_channels(args.channels)
    base = synthetic_faces(min(args.faces, BASE_FACES), seed=0)
    faces = np.tile(base, (-(-args.faces // len(base)), 1, 1))[: args.faces]
    result = bb.fit(faces, bb.FitConfig(), backend=backend)
    parts = batches_of(result.nets, args.batch)
    report = {
        "backend": backend.name,
        "faces": args.faces,
        "batch": args.batch,
        "grid": args.grid,
        "channels": list(channels),
        "host": platform.node(),
        "rates": {},
    }
    rates = report["rates"]

    def evaluate():
        for part in parts:
            backend.device_maps(part, grid, channels)  # what evaluate(device=True) runs

    rates["evaluate"] = args.faces / median_seconds(evaluate, args.repeats)
    if hasattr(backend, "evaluate_arrays"):
        nets = [backend.device_nets(p) for p in parts]
        outline = [backend.to_device(p.outline, backend.wp.vec2) for p in parts]

        def interleaved():
            for device_nets, edge in zip(nets, outline, strict=True):
                backend.evaluate_arrays(device_nets, result.config, grid, channels, edge)
            sync(backend)

        rates["interleaved"] = args.faces / median_seconds(interleaved, args.repeats)
    store = MemoryStore(result)
    if args.store:
        store = bb.open_store(args.store)  # a real store (bezier_batch.io.store)

    def drain(source):
        with bb.stream(source, args.batch, grid, channels, backend) as batches:
            for _ in batches:
                pass

    ok = int(np.sum(np.asarray(store.status) == 1))
    rates["stream nets"] = ok / median_seconds(lambda: drain(store), args.repeats)
    rates["stream fit"] = args.faces / median_seconds(lambda: drain(faces), args.repeats)
    report["stream_over_evaluate"] = rates["stream nets"] / rates["evaluate"]
    report["target"] = TARGET
    report["meets_target"] = report["stream_over_evaluate"] >= TARGET
    report["zero_copy"] = zero_copy(backend, parts[0], grid, channels)
    return report


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--backend", default="warp-cuda")
    parser.add_argument("--faces", type=int, default=16384)
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--grid", type=int, default=512)
    parser.add_argument("--channels", default="depth")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--store", help="a store (faces.zarr) to stream instead of memory")
    parser.add_argument("--json", type=Path, help="write the report here")
    args = parser.parse_args()
    report = run(args)
    print(
        f"{report['backend']}: {args.faces} faces, batches of {args.batch}, {args.grid}^2, "
        f"{','.join(report['channels'])}"
    )
    for name, rate in report["rates"].items():
        print(f"  {name:<12} {rate:>12,.0f} faces/s  {rate / report['rates']['evaluate']:6.2f}x")
    verdict = "meets" if report["meets_target"] else "MISSES"
    print(f"  stream nets / evaluate {report['stream_over_evaluate']:.2f} ({verdict} >= {TARGET})")
    print(f"  zero copy: {json.dumps(report['zero_copy'])}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
