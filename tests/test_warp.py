"""Warp-only behaviour: device selection, errors, device-resident buffers, chunking."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from test_backends import EVAL_TOL, assert_maps_close

import bezier_batch as bb
from bezier_batch import reference as ref
from bezier_batch.config import HOST_CHANNELS
from bezier_batch.synth import synthetic_faces

BACKEND_CHANNELS = tuple(c for c in bb.CHANNELS if c not in HOST_CHANNELS)  # backends' channels
wp = pytest.importorskip("warp")
warp_backend = pytest.importorskip("bezier_batch.backends.warp_backend")


@pytest.fixture(scope="module")
def cpu():
    return bb.get_backend("warp-cpu")


def cuda_available() -> bool:
    wp.init()
    return wp.is_cuda_available()


def test_names_and_devices(cpu):
    assert cpu.name == "warp-cpu" and cpu.device.is_cpu
    assert bb.get_backend("warp-cpu:cpu") is cpu  # one backend (and its caches) per device
    with pytest.raises(bb.BackendUnavailable, match="CPU device only"):
        bb.get_backend("warp-cpu:1")
    auto = bb.get_backend("auto")
    assert auto.name == ("warp-cuda:0" if cuda_available() else "warp-cpu")


def test_cuda_errors_say_how_to_fix():
    if not cuda_available():
        with pytest.raises(bb.BackendUnavailable, match="warp-cpu or numpy"):
            bb.get_backend("warp-cuda")
        return
    assert bb.get_backend("warp-cuda:0").name == bb.get_backend("warp-cuda").name == "warp-cuda:0"
    with pytest.raises(bb.BackendUnavailable, match="no such GPU"):
        bb.get_backend("warp-cuda:99")


def test_missing_warp_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "warp", None)  # import warp now raises ImportError
    with pytest.raises(bb.BackendUnavailable, match="pip install warp-lang"):
        warp_backend.cpu_backend()


def test_warp_prints_nothing_unless_verbose(tmp_path, real_face):
    np.save(tmp_path / "faces.npy", np.stack([real_face, real_face * 1.1]))
    for flags, loud in (([], False), (["--verbose"], True)):
        done = subprocess.run(
            [sys.executable, "-m", "bezier_batch.cli", "fit", str(tmp_path / "faces.npy")]
            + ["-o", str(tmp_path / "out"), "--outputs", "none", "--backend", "warp-cpu", "-q"]
            + ["--overwrite", *flags],
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert done.returncode == 0, done.stderr
        assert done.stderr == "" or loud, done.stderr
        assert ("Warp " in done.stdout + done.stderr) == loud, done.stdout + done.stderr


def test_kernel_hashes_need_no_code_generation(cpu):
    """A warm start loads cached kernels by their hash: computing it must not generate the
    code (a wp.static() of a loop variable would make it, seconds for the fit kernels)."""
    for kernel in (
        cpu.kernels_fit.fit_kernels(3, 3).fit_patches,
        cpu.kernels_fit.assemble_kernel(3, 3, 4, 480),
        cpu.kernels_fit.solve_kernels(3, 3).solve_patches,
        cpu.kernels_fit.mark_candidates,
        cpu.kernels_eval.point_kernels(3, 3).evaluate_points,
        cpu.kernels_eval.eval_kernels(3, 3).evaluate_grid_3,
        cpu.kernels_eval.tiles_kernels()[3, 8],
        cpu.kernels_eval.cross_outline,
    ):
        assert not kernel.module.has_unresolved_static_expressions, kernel.module.name


def test_fitted_nets_stay_on_the_device(cpu, real_face, monkeypatch):
    result = bb.fit(np.stack([real_face, real_face * 1.1]), bb.FitConfig(), backend=cpu)
    assert not result.nets.nets.flags.writeable
    kept = cpu.device_nets(result.nets)
    assert kept is cpu.device_nets(result.nets)
    assert kept.nets.shape == (2, 16, 16) and kept.nets.device == cpu.device

    def no_upload(*args):
        raise AssertionError("evaluate uploaded data that should already be on the device")

    monkeypatch.setattr(cpu, "to_device", no_upload)
    maps = cpu.evaluate(
        bb.ControlNets(result.config, result.nets.nets, result.nets.counts, result.nets.cond),
        bb.GridSpec(16),
        ("depth", "normal"),
    )
    assert maps.shape == (2, 16, 16, 4)


def test_kernels_compile_once_per_degree(cpu):
    assert cpu.kernels_fit.fit_kernels(3, 3) is cpu.kernels_fit.fit_kernels(3, 3)
    assert cpu.kernels_eval.eval_kernels(2, 4) is cpu.kernels_eval.eval_kernels(2, 4)


def test_chunked_launches_match_one_launch(cpu, real_face, monkeypatch):
    faces = np.stack([real_face, real_face * 1.1, real_face * 0.9])
    result = bb.fit(faces, bb.FitConfig(), backend="numpy")
    grid = bb.GridSpec(24, 20)
    budget = warp_backend.ROWS_BUDGET
    for evaluation in ("product", "split", "tiles", "grid"):
        monkeypatch.setattr(cpu, "evaluation", evaluation)
        monkeypatch.setattr(warp_backend, "ROWS_BUDGET", budget)
        whole = cpu.evaluate(result.nets, grid, BACKEND_CHANNELS)
        depth = cpu.evaluate(result.nets, grid, ("depth",))
        monkeypatch.setattr(warp_backend, "ROWS_BUDGET", 1)  # one face per launch
        np.testing.assert_array_equal(cpu.evaluate(result.nets, grid, BACKEND_CHANNELS), whole)
        np.testing.assert_array_equal(cpu.evaluate(result.nets, grid, ("depth",)), depth)
    monkeypatch.setattr(cpu, "span", 1)  # v3 with the GPU's threads: one column of 3 rows each
    monkeypatch.setattr(cpu, "rows_per_thread", 3)
    np.testing.assert_array_equal(cpu.evaluate(result.nets, grid, BACKEND_CHANNELS), whole)
    monkeypatch.setattr(cpu, "span", 4)  # strided columns, several a thread
    np.testing.assert_array_equal(cpu.evaluate(result.nets, grid, BACKEND_CHANNELS), whole)


@pytest.fixture(scope="module", params=["warp-cpu", "warp-cuda"])
def dense(request):
    """Both Warp devices (warp-cuda where a GPU is here): the dense-grid and shared-fit
    kernels."""
    if request.param == "warp-cuda" and not cuda_available():
        pytest.skip("no CUDA GPU here")
    return bb.get_backend(request.param)


@pytest.mark.parametrize(
    "config",
    [
        bb.FitConfig(param="canonical", smoothness=1e-4),  # coupled, 10 x 10: a dense operator
        bb.FitConfig(param="canonical", fit="patch", patches=(3, 5), degree=(2, 4)),
    ],
    ids=["coupled-10x10", "patch-3x5"],
)
@pytest.mark.parametrize("kernel", ["float32", "float32-pairs", "float64"])
@pytest.mark.parametrize("count", [1, 5, 70, 96])  # one face, part of a group, 3 groups
def test_shared_fit_kernels_match_the_reference(
    dense, monkeypatch, config, kernel, count, real_face
):
    """The default shared fit (warp-dense: one BLAS GEMM; GPUs: ``fit_shared32``) and each kernel
    (``fit_shared32``, float32 on transposed points, one or two faces a thread, and
    ``fit_shared``, float64) agree with the float64 reference, on batches that fill no whole
    thread group and ones that do."""
    faces = np.concatenate([synthetic_faces(count - 1, seed=9), real_face[None]])
    want = bb.fit(faces, config, backend="numpy").nets.nets
    default = bb.fit(faces, config, backend=dense).nets.nets
    monkeypatch.setattr(dense, "shared_fit", kernel.split("-")[0])
    monkeypatch.setattr(dense, "shared_per_thread", 2 if kernel.endswith("pairs") else 1)
    monkeypatch.setattr(dense, "_operators", {})
    got = bb.fit(faces, config, backend=dense).nets.nets
    # one operator a smoothness chosen; all well within float32's reach
    assert all(op.operator32 is not None for op in dense._operators.values())
    scale = np.abs(want).max()
    assert np.abs(default - want).max() <= 1e-5 * scale
    assert np.abs(got - want).max() <= 1e-5 * scale


def test_shared_fit_keeps_float64_for_operators_whose_rounding_would_show(
    dense, monkeypatch, real_face
):
    """The paper's operators (ridge 1e-9, no smoothness: row sums of |entries| in the
    thousands) are applied in float64 (``fit_shared``) even where float32 is asked for."""
    config = bb.FitConfig.paper(param="canonical", patches=(4, 4))
    faces = np.stack([real_face, real_face * 1.1])
    monkeypatch.setattr(dense, "shared_fit", "float32")
    monkeypatch.setattr(dense, "_operators", {})
    got = bb.fit(faces, config, backend=dense).nets.nets
    (operator,) = dense._operators.values()
    assert operator.operator32 is None
    want = bb.fit(faces, config, backend="numpy").nets.nets  # the points' float32 rounding
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5 * np.abs(want).max())  # shows


# (degree, patches, grid H x W, faces): the dense kernels' edges: a single face, grids that are
# no multiple of a thread's 4 columns or its rows, 1 x 1 and 8 x 8 layouts, degrees 1 to 5
DENSE_CASES = [
    ((3, 3), (4, 4), (1, 1), 1),
    ((3, 3), (4, 4), (7, 13), 3),
    ((3, 3), (4, 4), (1000, 3), 2),
    ((1, 1), (1, 1), (33, 20), 3),
    ((2, 2), (8, 8), (40, 36), 2),
    ((4, 4), (3, 3), (16, 16), 3),
    ((5, 5), (2, 2), (9, 12), 1),
    ((2, 4), (4, 4), (21, 28), 3),
]
CHANNEL_SETS = [("depth",), ("depth", "mask"), BACKEND_CHANNELS, ("mask", "normal")]
#: the dense-grid kernels: v9 and v10 (depth alone as tiled products; other channels by v4), v4, v3
EVALUATIONS = ["product", "split", "tiles", "grid"]


@pytest.mark.parametrize("evaluation", EVALUATIONS)
@pytest.mark.parametrize("case", DENSE_CASES, ids=lambda c: f"p{c[0]}-k{c[1]}-g{c[2]}-f{c[3]}")
def test_dense_kernels_match_the_reference(dense, monkeypatch, evaluation, case, real_face):
    degree, patches, (height, width), count = case
    monkeypatch.setattr(dense, "evaluation", evaluation)
    faces = np.concatenate([synthetic_faces(count - 1, seed=count), real_face[None]])
    result = bb.fit(faces, bb.FitConfig(degree=degree, patches=patches), backend="numpy")
    grid = bb.GridSpec(height, width)
    for channels in CHANNEL_SETS:
        want = ref.evaluate(result.nets, grid, channels)
        got = dense.evaluate(result.nets, grid, channels)
        if height * width == 1:  # no range to be relative to
            np.testing.assert_allclose(got, want, rtol=EVAL_TOL, atol=1e-4)
        else:
            assert_maps_close(got, want, result.nets, grid, channels, EVAL_TOL)


@pytest.mark.parametrize("evaluation", EVALUATIONS)
@pytest.mark.parametrize("degree", [(1, 2), (3, 3), (2, 4)])
def test_dense_kernels_blend_a_partition_of_unity(dense, monkeypatch, evaluation, degree):
    """Every patch's net at one constant point: the blend of the patches is that point."""
    monkeypatch.setattr(dense, "evaluation", evaluation)
    config = bb.FitConfig(degree=degree, patches=(5, 3), blend="gaussian")
    shape = (2, config.layout.count, degree[0] + 1, degree[1] + 1, 3)
    point = np.array([0.25, -0.5, 0.75])
    nets = ref.ControlNets(config, np.broadcast_to(point, shape).copy(), None, None)
    maps = dense.evaluate(nets, bb.GridSpec(19, 24), ("depth", "position"))
    np.testing.assert_allclose(maps[..., 0], point[2], atol=1e-6)
    depth = dense.evaluate(nets, bb.GridSpec(19, 24), ("depth",))
    np.testing.assert_allclose(depth, point[2], atol=1e-6)
    np.testing.assert_allclose(
        maps[..., 1:], np.broadcast_to(point, maps.shape[:-1] + (3,)), atol=1e-6
    )


@pytest.mark.parametrize("evaluation", EVALUATIONS)
@pytest.mark.parametrize("degree", [(1, 1), (3, 2)])
def test_dense_kernels_reproduce_polynomials_of_the_fitted_degree(
    dense, monkeypatch, evaluation, degree, rng
):
    monkeypatch.setattr(dense, "evaluation", evaluation)
    p, q = degree
    uv = rng.uniform(0, 1, (3000, 2))
    config = bb.FitConfig(patches=(3, 2), degree=degree, ridge=1e-12, smoothness=0.0, param="given")
    coeffs = rng.normal(size=(p + 1, q + 1, 3))
    surface = np.einsum(
        "ni,nj,ijd->nd", uv[:, :1] ** np.arange(p + 1), uv[:, 1:] ** np.arange(q + 1), coeffs
    )
    nets = dense.fit(uv, surface[None], config)
    grid = bb.GridSpec(17, 12)
    u, v = grid.axes()
    uu, vv = np.meshgrid(u, v)
    truth = np.einsum(
        "hwi,hwj,ijd->hwd",
        uu[..., None] ** np.arange(p + 1),
        vv[..., None] ** np.arange(q + 1),
        coeffs,
    )
    got = dense.evaluate(nets, grid, ("position",))[0]
    assert np.abs(got - truth).max() <= 1e-4 * np.ptp(truth)
    depth = dense.evaluate(nets, grid, ("depth",))[0, ..., 0]
    assert np.abs(depth - truth[..., 2]).max() <= 1e-4 * np.ptp(truth)


def test_measure_is_the_fused_landmark_error(cpu, real_face):
    faces = np.stack([real_face, real_face * 1.05])
    result = bb.fit(faces, bb.FitConfig(), backend=cpu)
    errors, rmse, largest = cpu.measure(result.nets, result.uv, result.points)
    np.testing.assert_allclose(errors, result.errors, rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(rmse, result.rmse, rtol=1e-4)
    np.testing.assert_allclose(largest, result.max_error, rtol=1e-4)


def test_device_interface_matches_host_interface(cpu, real_face):
    config = bb.FitConfig(degree=(2, 3), patches=(3, 4))
    result = bb.fit(real_face, config, backend="numpy")
    uv = cpu.to_device(result.uv, wp.vec2)
    points = cpu.to_device(result.points, wp.vec3)
    weights = cpu.to_device(np.ones(result.uv.shape[:2]), float)
    fitted = cpu.fit_arrays(uv, points, config, weights)
    maps = cpu.evaluate_arrays(fitted, config, bb.GridSpec(32), ("depth",)).numpy()
    want = ref.evaluate(result.nets, bb.GridSpec(32), ("depth",))
    assert np.abs(maps - want).max() <= 1e-4 * np.ptp(want)


@pytest.mark.parametrize(
    "degree, patches, blend",
    [((3, 3), (4, 4), "smooth"), ((1, 5), (3, 2), "gaussian"), ((5, 5), (6, 6), "smooth")],
)
def test_cpu_depth_and_mask_match_the_reference(
    cpu, real_face, monkeypatch, degree, patches, blend
):
    """The CPU's own path for depth and mask maps (BLAS depth, 8-float mask runs): either
    channel alone or both in either order, rows of a length that is no multiple of 8 floats,
    into recycled buffers, all faces in one launch and one face per launch."""
    faces = np.concatenate([synthetic_faces(4, seed=sum(degree)), real_face[None]])
    config = bb.FitConfig(degree=degree, patches=patches, blend=blend)
    nets = bb.fit(faces, config, backend="numpy").nets
    for budget in (warp_backend.ROWS_BUDGET, 1):
        monkeypatch.setattr(warp_backend, "ROWS_BUDGET", budget)
        for grid in (bb.GridSpec(37, 29), bb.GridSpec(64)):
            for channels in (("depth",), ("mask",), ("depth", "mask"), ("mask", "depth")):
                out = cpu.host_array((nets.faces, *grid.shape, len(channels)))
                out.fill(np.nan)  # every value must be written
                cpu.evaluate_async(nets, grid, channels, out)()
                want = ref.evaluate(nets, grid, channels)
                assert_maps_close(out, want, nets, grid, channels, EVAL_TOL)


# (degree, patches, faces): the staged per-face fit's edges: one face, batches that are no
# multiple of a block's faces (4 for 16 patches), layouts 1 x 1 and 8 x 8, degrees 1 to 5
# and mixed (2, 4)
FIT_CASES = [
    ((3, 3), (4, 4), 1),
    ((3, 3), (4, 4), 7),
    ((1, 1), (1, 1), 5),
    ((2, 2), (8, 8), 3),
    ((4, 4), (2, 3), 2),
    ((5, 5), (2, 2), 3),
    ((2, 4), (4, 4), 6),
    ((3, 3), (4, 4), 70),  # v12: two whole groups of 32 faces and part of a third
]


def staged_and_thread(backend, monkeypatch, faces, config, weights=None):
    """bb.fit of ``faces`` with the staged kernels (v9) and with fit_patches (v3); checks that
    fit_patches on transposed inputs (v12) gives v3's nets exactly (the same sums)."""
    monkeypatch.setattr(backend, "fitting", "staged")
    staged = bb.fit(faces, config, backend=backend, weights=weights)
    monkeypatch.setattr(backend, "fitting", "thread")
    thread = bb.fit(faces, config, backend=backend, weights=weights)
    monkeypatch.setattr(backend, "fitting", "transposed")
    transposed = bb.fit(faces, config, backend=backend, weights=weights)
    for name in ("nets", "counts", "cond"):
        np.testing.assert_array_equal(getattr(transposed.nets, name), getattr(thread.nets, name))
    monkeypatch.setattr(backend, "fitting", "staged")
    return staged, thread


def assert_nets_close(got, want, tol):
    """Nets within ``tol`` of each face's coordinate range; counts equal; cond estimates in
    the parity tests' bounds."""
    np.testing.assert_array_equal(got.counts, want.counts)
    span = np.ptp(want.nets.reshape(want.faces, -1, 3), axis=1)[:, None, None, None]
    error = (np.abs(got.nets - want.nets) / span).max()
    assert error <= tol, f"nets differ by {error:.2e} of the range"
    assert np.all(got.cond <= want.cond * (1 + 1e-3))
    assert np.all(got.cond >= 0.5 * want.cond)


@pytest.mark.parametrize("case", FIT_CASES, ids=lambda c: f"p{c[0]}-k{c[1]}-f{c[2]}")
def test_staged_fit_matches_the_reference(dense, monkeypatch, case, real_face):
    degree, patches, count = case
    faces = np.concatenate([synthetic_faces(count - 1, seed=count), real_face[None]])
    config = bb.FitConfig(degree=degree, patches=patches)
    want = bb.fit(faces, config, backend="numpy")
    staged, thread = staged_and_thread(dense, monkeypatch, faces, config)
    assert_nets_close(staged.nets, want.nets, EVAL_TOL)
    assert_nets_close(thread.nets, want.nets, EVAL_TOL)


def test_staged_fit_takes_the_float64_fallback_in_paper_mode(dense, monkeypatch, real_face):
    """Paper mode: patches whose condition is far above FLOAT32_CONDITION (so their estimate,
    >= half of it, is too) are solved by solve_fallback in float64, within 1e-4 of range."""
    faces = np.concatenate([synthetic_faces(4, seed=11), real_face[None]])
    config = bb.FitConfig.paper()
    want = bb.fit(faces, config, backend="numpy")
    assert (want.nets.cond >= 2 * dense.kernels_fit.FLOAT32_CONDITION).mean() > 0.25
    assert (want.nets.cond < 0.5 * dense.kernels_fit.FLOAT32_CONDITION).any()  # both paths
    staged, _ = staged_and_thread(dense, monkeypatch, faces, config)
    assert_nets_close(staged.nets, want.nets, 1e-4)


def test_staged_fit_of_empty_and_sparse_patches(dense, monkeypatch, real_face):
    """A patch with no candidate on any face (every landmark of its window weighted 0) and
    patches with one to three landmarks: the regularised nets of the reference, as fit_patches
    gives them."""
    faces = np.concatenate([synthetic_faces(5, seed=5), real_face[None]])
    config = bb.FitConfig(patches=(4, 4))
    uv = bb.fit(faces, config, backend="numpy").uv
    weights = np.ones(uv.shape[:2])
    weights[(uv[..., 0] < 0.45) & (uv[..., 1] < 0.45)] = 0.0  # patch 0's window and more
    few = np.flatnonzero((uv[-1, :, 0] > 0.68) & (uv[-1, :, 1] > 0.68))
    weights[:, few[3:]] = 0.0  # the top-right corner keeps at most 3 landmarks
    weights[:-1, few[:3]] = 0.0  # on the last face only
    want = bb.fit(faces, config, backend="numpy", weights=weights)
    assert want.nets.counts[:, 0].max() == 0 and 0 < want.nets.counts[-1, -1] <= 3
    staged, thread = staged_and_thread(dense, monkeypatch, faces, config, weights)
    assert_nets_close(staged.nets, want.nets, EVAL_TOL)
    np.testing.assert_allclose(staged.nets.nets, thread.nets.nets, rtol=0, atol=1e-5)
