"""How far a shared operator applied in float32 lands from float64: the measurement behind
``warp_backend.SHARED_FLOAT32_ROWSUM`` (which operators ``fit_shared32`` may apply).

For each configuration: the shared operator A (K C, L) of synthetic faces' canonical uv
(``systems.shared_operator``), its largest row sum of |entries|, the largest condition number
of its systems, and the largest error of A P summed in float32 one landmark at a time (as the
kernel does) against float64, over the largest |net|.

    python bench/shared_float32_probe.py [--faces 64]
"""

from __future__ import annotations

import argparse

import numpy as np

import bezier_batch as bb
from bezier_batch import systems
from bezier_batch.backends import numpy_backend

CASES = {
    "patch 4x4, 1e-4": dict(fit="patch", patches=(4, 4), penalty="differences", smoothness=1e-4),
    "patch 3x5 (2, 4), 1e-4": dict(
        fit="patch", patches=(3, 5), degree=(2, 4), penalty="differences", smoothness=1e-4
    ),
    "patch 4x4, no smoothness": dict(
        fit="patch", patches=(4, 4), penalty="differences", smoothness=0.0
    ),
    "coupled 4x4, 1e-6": dict(patches=(4, 4), smoothness=1e-6),
    "coupled 10x10 bending, 3e-8": dict(smoothness=3e-8),
    "paper 4x4": dict(paper=True, patches=(4, 4)),
    "paper 8x8": dict(paper=True, patches=(8, 8)),
}


def prepared(faces: np.ndarray, config: bb.FitConfig):
    """(uv (L, 2), points (F, L, 3)) that ``bb.fit`` hands its backend."""
    seen = {}
    fit = numpy_backend.NumpyBackend.fit

    def spy(self, uv, points, cfg, weights=None):
        seen["args"] = (uv, points)
        return fit(self, uv, points, cfg, weights)

    numpy_backend.NumpyBackend.fit = spy
    try:
        bb.fit(faces, config, backend="numpy")
    finally:
        numpy_backend.NumpyBackend.fit = fit
    return seen["args"]


def probe(faces: np.ndarray, fields: dict) -> dict:
    fields = dict(fields)
    if fields.pop("paper", False):
        config = bb.FitConfig.paper(param="canonical", **fields)
    else:
        config = bb.FitConfig(param="canonical", **fields)
    uv, points = prepared(faces, config)
    operator, _, cond = systems.shared_operator(uv, np.ones(len(uv)), config)
    a = operator.reshape(-1, operator.shape[-1])
    exact = np.einsum("jl,fld->fjd", a, points)
    a32, p32 = a.astype(np.float32), points.astype(np.float32)
    single = np.zeros(exact.shape, np.float32)
    for m in range(a.shape[1]):
        single += a32[None, :, m, None] * p32[:, m, None, :]
    return {
        "row_sum": float(np.abs(a).sum(axis=1).max()),
        "cond": float(np.max(cond)),
        "error": float(np.abs(single - exact).max() / np.abs(exact).max()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--faces", type=int, default=64)
    args = parser.parse_args()
    faces = bb.synthetic_faces(args.faces, seed=3)
    print(f"{'operator':<30}{'row sum':>10}{'cond':>12}{'float32 error':>16}")
    for name, fields in CASES.items():
        r = probe(faces, fields)
        print(f"{name:<30}{r['row_sum']:>10.1f}{r['cond']:>12.3g}{r['error']:>16.2e}")


if __name__ == "__main__":
    main()
