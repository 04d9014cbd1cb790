"""Every backend against the reference: one test body per backend (the ``backend`` fixture).

Errors are the largest absolute difference divided by the reference channel's range (max - min):
<= 1e-5 when evaluating the reference's own nets, <= 1e-4 for fit and evaluate together.
Normals are compared as vectors where the reference normal is well defined (inside the face
mask: outside, far from the landmarks, a regularised net can fold so that S_u x S_v nearly
vanishes); masks must agree except at pixel centres within 1e-6 of the outline.
"""

from __future__ import annotations

from multiprocessing import shared_memory

import numpy as np
import pytest

import bezier_batch as bb
from bezier_batch import params
from bezier_batch import reference as ref
from bezier_batch.config import HOST_CHANNELS
from bezier_batch.synth import synthetic_faces

EVAL_TOL = 1e-5
FIT_TOL = 1e-4
NORMAL_TOL = 1e-4
ALL = tuple(c for c in bb.CHANNELS if c not in HOST_CHANNELS)  # what backends evaluate

# (param, degree, patches, blend): degrees 1..5 and patch grids 1..6 in both directions
CASES = [
    ("bbox", (3, 3), (4, 4), "smooth"),
    ("canonical", (3, 3), (4, 4), "gaussian"),
    ("bbox", (1, 1), (1, 1), "gaussian"),
    ("bbox", (2, 2), (6, 6), "smooth"),
    ("canonical", (5, 5), (6, 6), "smooth"),
    ("bbox", (4, 4), (2, 3), "gaussian"),
    ("canonical", (1, 5), (3, 2), "smooth"),
    ("bbox", (5, 2), (5, 1), "smooth"),
]
CASE_IDS = ["-".join(map(str, (c[0], *c[1], "x".join(map(str, c[2])), c[3]))) for c in CASES]


def config_of(case, **overrides) -> bb.FitConfig:
    param, degree, patches, blend = case
    return bb.FitConfig(param=param, degree=degree, patches=patches, blend=blend, **overrides)


def fresh_faces(rng, real_face, count=3) -> np.ndarray:
    """``count`` synthetic faces of a random seed, then the bundled real face."""
    synthetic = synthetic_faces(count, seed=int(rng.integers(2**31)))
    return np.concatenate([synthetic, real_face[None]])


def slots(channels) -> dict[str, slice]:
    layout, at = {}, 0
    for name in channels:
        layout[name] = slice(at, at + bb.CHANNELS[name])
        at += bb.CHANNELS[name]
    return layout


def outline_distance(outline: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Distance from points (N,) to the closed polygon outline (B, 2)."""
    a = outline[None]
    b = np.roll(outline, -1, axis=0)[None]
    x = np.stack([u, v], -1)[:, None]
    edge = b - a
    t = np.clip(((x - a) * edge).sum(-1) / np.maximum((edge**2).sum(-1), 1e-300), 0, 1)
    return np.linalg.norm(x - (a + t[..., None] * edge), axis=-1).min(axis=1)


def assert_maps_close(got, want, nets: bb.ControlNets, grid: bb.GridSpec, channels, tol):
    """Every channel of ``got`` against the reference maps ``want`` (F, H, W, C); float32
    outputs (float64 from the reference itself)."""
    assert got.shape == want.shape and got.dtype in (np.float32, want.dtype)
    assert np.isfinite(got).all()
    layout = slots(channels)
    inside = ref.grid_mask(nets.outline, 0, nets.faces, grid) > 0
    if "mask" in layout:
        u, v = grid.axes()
        uu, vv = np.meshgrid(u, v)
        differs = got[..., layout["mask"]][..., 0] != want[..., layout["mask"]][..., 0]
        for f in np.unique(np.nonzero(differs)[0]):
            polygon = nets.outline[f if len(nets.outline) > 1 else 0]
            rows, cols = np.nonzero(differs[f])
            near = outline_distance(polygon, uu[rows, cols], vv[rows, cols])
            assert near.max() <= 1e-6, f"mask differs {near.max():.2e} from the outline"
    for name, sl in layout.items():
        g, w = got[..., sl].astype(np.float64), want[..., sl]
        if name == "normal":
            error = np.abs(g - w).max(axis=-1)[inside].max(initial=0.0)
            assert error <= NORMAL_TOL, f"normal: {error:.2e}"
        elif name != "mask":
            span = np.ptp(w, axis=(1, 2, 3), keepdims=True)
            error = (np.abs(g - w) / span).max()
            assert error <= tol, f"{name}: {error:.2e} > {tol:.0e}"


@pytest.mark.parametrize("case", CASES, ids=CASE_IDS)
def test_fit_and_evaluate_match_the_reference(backend, case, rng, real_face):
    faces = fresh_faces(rng, real_face)
    config = config_of(case)
    want = bb.fit(faces, config, backend="numpy")
    got = bb.fit(faces, config, backend=backend)
    np.testing.assert_array_equal(got.nets.counts, want.nets.counts)
    assert np.all(got.nets.cond <= want.nets.cond * (1 + 1e-3))
    assert np.all(got.nets.cond >= 0.5 * want.nets.cond)  # an estimate is allowed
    grid = bb.GridSpec(48, 64)
    maps = backend.evaluate(got.nets, grid, ALL)
    assert_maps_close(maps, ref.evaluate(want.nets, grid, ALL), want.nets, grid, ALL, FIT_TOL)
    scale = np.abs(want.points).max()
    np.testing.assert_allclose(got.errors, want.errors, rtol=0, atol=FIT_TOL * scale)


@pytest.mark.parametrize("case", CASES, ids=CASE_IDS)
def test_evaluating_reference_nets_matches(backend, case, rng, real_face):
    want = bb.fit(fresh_faces(rng, real_face, count=2), config_of(case), backend="numpy")
    grid = bb.GridSpec(40, 56)
    for channels in (ALL, ("depth",), ("mask", "position"), ("normal", "depth")):
        maps = backend.evaluate(want.nets, grid, channels)
        assert_maps_close(
            maps, ref.evaluate(want.nets, grid, channels), want.nets, grid, channels, EVAL_TOL
        )
    probe = rng.uniform(0, 1, (200, 2))
    for uv in (probe, np.broadcast_to(probe, (want.nets.faces, 200, 2))):
        got = backend.evaluate_points(want.nets, uv)
        truth = ref.evaluate_points(want.nets, uv)
        span = np.ptp(truth, axis=1, keepdims=True)
        assert (np.abs(got - truth) / span).max() <= EVAL_TOL


@pytest.mark.parametrize("size", [(512, 512), (300, 200)])
def test_large_grids(backend, size, rng, real_face):
    want = bb.fit(real_face, bb.FitConfig(param="canonical"), backend="numpy")
    grid = bb.GridSpec(*size)
    channels = ("depth", "mask") if size[0] == 512 else ALL
    maps = backend.evaluate(want.nets, grid, channels)
    assert_maps_close(
        maps, ref.evaluate(want.nets, grid, channels), want.nets, grid, channels, EVAL_TOL
    )


@pytest.mark.parametrize("param", ["bbox", "canonical"])
def test_weights_leave_landmarks_out(backend, param, rng, real_face):
    faces = fresh_faces(rng, real_face, count=1)
    config = bb.FitConfig(param=param)
    shared = (rng.uniform(size=468) > 0.2).astype(float)
    per_face = (rng.uniform(size=(len(faces), 468)) > 0.3).astype(float)
    for weights in (shared, per_face):
        want = bb.fit(faces, config, backend="numpy", weights=weights)
        got = bb.fit(faces, config, backend=backend, weights=weights)
        np.testing.assert_array_equal(got.nets.counts, want.nets.counts)
        grid = bb.GridSpec(32)
        maps = backend.evaluate(got.nets, grid, ("position",))
        assert_maps_close(
            maps,
            ref.evaluate(want.nets, grid, ("position",)),
            want.nets,
            grid,
            ("position",),
            FIT_TOL,
        )


def test_paper_mode_reaches_the_fit_tolerance(backend, rng, real_face):
    """A tiny ridge: condition numbers up to ~1e8, where float32 normal equations fail."""
    faces = fresh_faces(rng, real_face, count=1)
    config = bb.FitConfig.paper()
    want = bb.fit(faces, config, backend="numpy")
    got = bb.fit(faces, config, backend=backend)
    assert want.nets.cond.max() > 1e6
    grid = bb.GridSpec(40)
    maps = backend.evaluate(got.nets, grid, ("position",))
    assert_maps_close(
        maps, ref.evaluate(want.nets, grid, ("position",)), want.nets, grid, ("position",), FIT_TOL
    )


def test_sparse_and_empty_patches_stay_finite(backend, rng):
    uv = rng.uniform(0.0, 0.2, (7, 2))  # every landmark in one corner
    points = rng.normal(size=(7, 3))
    config = bb.FitConfig(patches=(6, 6), param="given")
    result = bb.fit(points, config, uv=uv, backend=backend)
    assert np.isfinite(result.nets.nets).all() and np.isfinite(result.nets.cond).all()
    assert result.nets.counts.min() == 0 and result.nets.counts.max() <= 7
    maps = result.evaluate(64, "all")
    assert all(np.isfinite(m).all() for m in maps.values())


def test_normals_of_a_plane(backend, rng):
    uv = rng.uniform(0, 1, (500, 2))
    points = np.column_stack([uv[:, 0], 1 - uv[:, 1], -(0.3 * uv[:, 0] - 0.2 * uv[:, 1])])
    result = bb.fit(points, bb.FitConfig(param="given"), uv=uv, backend=backend)
    normal = result.evaluate(16, "normal")["normal"][0]
    expected = np.array([-0.3, 0.2, 1.0]) / np.linalg.norm([-0.3, 0.2, 1.0])
    np.testing.assert_allclose(
        normal.reshape(-1, 3), np.broadcast_to(expected, (256, 3)), atol=1e-5
    )


def test_mask_is_the_face_outline(backend, real_face):
    for param in ("bbox", "canonical"):
        result = bb.fit(real_face, bb.FitConfig(param=param), backend=backend)
        mask = result.evaluate(128, "mask")["mask"][0]
        assert set(np.unique(mask)) == {0.0, 1.0}
        assert mask[0, 0] == mask[-1, -1] == 0.0
        uv = result.uv if result.uv.ndim == 2 else result.uv[0]
        col = np.clip((uv[:, 0] * 128).astype(int), 0, 127)
        row = np.clip(((1 - uv[:, 1]) * 128).astype(int), 0, 127)
        assert mask[row, col].mean() > 0.9


def test_rmse_and_holdout_follow_the_reference(backend, real_face):
    config = bb.FitConfig()
    want = bb.fit(real_face, config, backend="numpy")
    got = bb.fit(real_face, config, backend=backend)
    np.testing.assert_allclose(got.rmse, want.rmse, rtol=1e-4)
    np.testing.assert_allclose(got.max_error, want.max_error, rtol=1e-3)
    held = bb.holdout_rmse(real_face, config, folds=3, backend=backend)
    np.testing.assert_allclose(held, bb.holdout_rmse(real_face, config, folds=3), rtol=1e-4)


def test_evaluate_accepts_nets_from_elsewhere(backend, real_face):
    """Nets built on the host (another backend, a file) evaluate the same as fitted ones."""
    result = bb.fit(real_face, bb.FitConfig(), backend="numpy")
    copied = bb.ControlNets(
        result.config,
        result.nets.nets.copy(),
        result.nets.counts,
        result.nets.cond,
        result.nets.outline,
    )
    grid = bb.GridSpec(24)
    a = backend.evaluate(result.nets, grid, ("position",))
    np.testing.assert_array_equal(a, backend.evaluate(copied, grid, ("position",)))
    uv = params.parameterise(result.points, result.config)
    assert backend.evaluate_points(copied, uv).shape == (1, 468, 3)


@pytest.mark.parametrize("degree", [(1, 1), (3, 3)])
def test_polynomials_of_the_fitted_degree_are_reproduced(backend, degree, rng):
    p, q = degree
    uv = rng.uniform(0, 1, (3000, 2))
    config = bb.FitConfig(patches=(2, 3), degree=degree, ridge=1e-12, smoothness=0.0, param="given")
    coeffs = rng.normal(size=(p + 1, q + 1, 3))
    powers = uv[:, :1] ** np.arange(p + 1), uv[:, 1:] ** np.arange(q + 1)
    surface = np.einsum("ni,nj,ijd->nd", *powers, coeffs)
    nets = backend.fit(uv, surface[None], config)
    probe = rng.uniform(0, 1, (500, 2))
    truth = np.einsum(
        "ni,nj,ijd->nd", probe[:, :1] ** np.arange(p + 1), probe[:, 1:] ** np.arange(q + 1), coeffs
    )
    error = np.abs(backend.evaluate_points(nets, probe)[0] - truth).max()
    assert error <= FIT_TOL * np.ptp(truth), error


def test_pipeline_is_invariant_to_image_translation_and_scale(backend, real_face):
    moved = real_face * 1.7 + np.array([0.1, -0.2, 0.05])
    a, b = bb.fit(real_face, backend=backend), bb.fit(moved, backend=backend)
    np.testing.assert_allclose(b.nets.nets, 1.7 * a.nets.nets, atol=1e-6)
    np.testing.assert_allclose(b.rmse, 1.7 * a.rmse, rtol=1e-4)


def test_duplicating_every_landmark_changes_nothing(backend, rng):
    uv = rng.uniform(0, 1, (468, 2))
    points = rng.normal(size=(1, 468, 3))
    config = bb.FitConfig(param="given", ridge=1e-3, smoothness=1e-2)
    once = backend.fit(uv, points, config).nets
    tenfold = backend.fit(np.tile(uv, (10, 1)), np.tile(points, (1, 10, 1)), config).nets
    np.testing.assert_allclose(tenfold, once, atol=1e-5)


def test_iris_landmarks_are_ignored(backend, real_face):
    iris = np.concatenate([real_face, real_face[:10] + 0.01])
    np.testing.assert_array_equal(
        bb.fit(iris, backend=backend).nets.nets, bb.fit(real_face, backend=backend).nets.nets
    )


def asynchronous(backend):
    if not hasattr(backend, "evaluate_async"):
        pytest.skip(f"{backend.name} evaluates synchronously only (no evaluate_async)")
    return backend


def test_evaluate_async_fills_host_buffers_like_evaluate(backend, real_face):
    engine = asynchronous(backend)
    faces = np.concatenate([real_face[None], bb.synthetic_faces(5, seed=4)])
    grid, channels = bb.GridSpec(40, 56), ("depth", "normal", "mask")
    chunks = [bb.fit(faces[:4], backend=engine), bb.fit(faces[2:], backend=engine)]
    out = [engine.host_array((len(r), 40, 56, 5)) for r in chunks]
    waits = [
        engine.evaluate_async(r.nets, grid, channels, o) for r, o in zip(chunks, out, strict=True)
    ]
    waits[0]()  # the first chunk's maps, while the second one's may still be on the way
    later = bb.fit(faces[1:3], backend=engine)  # device work queued behind the copies
    waits[1]()
    for result, maps in zip(chunks, out, strict=True):
        np.testing.assert_array_equal(maps, engine.evaluate(result.nets, grid, channels))
    np.testing.assert_array_equal(later.rmse, chunks[0].rmse[1:3])


def test_evaluate_async_fills_shared_memory(backend, real_face):
    """The writer processes' buffers: ``host_array`` on shared memory (page-locked on GPUs)."""
    engine = asynchronous(backend)
    result = bb.fit(np.stack([real_face, real_face * 1.01]), backend=engine)
    grid, channels = bb.GridSpec(24, 32), ("depth", "mask")
    memory = shared_memory.SharedMemory(create=True, size=2 * 24 * 32 * 2 * 4 + 100)
    try:
        out = engine.host_array((2, 24, 32, 2), memory.buf)
        assert np.shares_memory(out, np.frombuffer(memory.buf, np.uint8))
        engine.evaluate_async(result.nets, grid, channels, out)()
        np.testing.assert_array_equal(out, engine.evaluate(result.nets, grid, channels))
        del out  # unlocks the pages on a GPU, then the memory can close
    finally:
        memory.close()
        memory.unlink()


def test_evaluate_async_refuses_an_unfit_buffer(backend, real_face):
    engine = asynchronous(backend)
    result = bb.fit(real_face, backend=engine)
    grid = bb.GridSpec(16)
    for bad in (np.zeros((1, 16, 16, 1), np.float32), np.zeros((1, 16, 16, 2), np.float64)):
        with pytest.raises(ValueError, match="C-contiguous float32 array of shape"):
            engine.evaluate_async(result.nets, grid, ("depth", "mask"), bad)
