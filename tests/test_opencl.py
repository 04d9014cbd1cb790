"""The OpenCL backend: device selection, errors, caches, and accuracy against the reference.

Runs on the device that BEZIER_BATCH_OPENCL_DEVICE names, else the first GPU, else the first
device (PoCL on CI). Tolerances: largest absolute difference / range of the reference channel
<= 1e-5 for evaluating given control nets, <= 1e-4 for fit and evaluate together; normals are
compared inside the face mask, where the surface is regular (outside, far from the landmarks,
the regularised net can fold so that S_u x S_v nearly vanishes and no float32 normal is stable).
"""

from __future__ import annotations

import os
import sys
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

import bezier_batch as bb
from bezier_batch import reference
from bezier_batch.backends import opencl_backend as ob
from bezier_batch.config import HOST_CHANNELS
from bezier_batch.synth import synthetic_faces

EVAL_TOL = 1e-5
FIT_TOL = 1e-4
ALL = tuple(c for c in bb.CHANNELS if c not in HOST_CHANNELS)  # what backends evaluate


def unavailable(exc: Exception):
    if os.environ.get("BEZIER_BATCH_REQUIRE_BACKENDS") == "1":
        pytest.fail(f"required backend unavailable: {exc}")
    pytest.skip(f"unavailable: {exc}")


@pytest.fixture(scope="module")
def cl_backend():
    try:
        return ob.OpenCLBackend()
    except bb.BackendUnavailable as exc:
        unavailable(exc)


@pytest.fixture(scope="module")
def faces(real_face):
    return np.concatenate([synthetic_faces(2, seed=7), real_face[None]])


def channel_errors(got: np.ndarray, want: np.ndarray, channels) -> dict[str, float]:
    """Channel -> max |got - want| / range(want) (normals inside the mask), or differing
    mask pixels."""
    layout, at = {}, 0
    for name in channels:
        layout[name] = slice(at, at + bb.CHANNELS[name])
        at += bb.CHANNELS[name]
    regular = np.ones(want.shape[:-1], bool)
    if "mask" in layout:
        regular = want[..., layout["mask"]][..., 0] > 0
    errors = {}
    for name, sl in layout.items():
        g, w = got[..., sl], want[..., sl]
        if name == "mask":
            errors[name] = float(np.count_nonzero(g != w))
            continue
        where = regular if name == "normal" else np.ones(w.shape[:-1], bool)
        spread = np.ptp(w[where], axis=0)
        errors[name] = float((np.abs(g - w)[where].max(axis=0) / spread).max())
    return errors


def assert_close(got, want, channels, tol):
    errors = channel_errors(got, want, channels)
    assert got.dtype == np.float32 and got.shape == want.shape
    bad = {k: v for k, v in errors.items() if v > (0 if k == "mask" else tol)}
    assert not bad, f"errors over {tol} (mask: differing pixels): {errors}"


# -- device selection ------------------------------------------------------------------------


def test_device_names_build_backends(cl_backend):
    names = ob.device_names()
    assert cl_backend.name in names
    for name in names:
        assert name.startswith("opencl:") and name.count(":") == 2
        try:
            assert bb.get_backend(name).name == name
        except bb.BackendUnavailable as exc:  # a PoCL whose LLVM predates this CPU
            assert "cannot compile kernels" in str(exc) and name != cl_backend.name


def test_name_syntax_platform_substring_and_index(cl_backend):
    _, platform, index = cl_backend.name.split(":")
    assert bb.get_backend(f"opencl:{platform.lower()}:{index}").name == cl_backend.name
    assert bb.get_backend(f"opencl:{platform.upper()}").name == f"opencl:{platform}:0"
    assert isinstance(cl_backend, bb.Backend)


def test_name_errors_list_devices(cl_backend):
    _, platform, _ = cl_backend.name.split(":")
    with pytest.raises(bb.BackendUnavailable, match="no OpenCL platform matches.*devices here"):
        bb.get_backend("opencl:NoSuchPlatformAnywhere")
    with pytest.raises(bb.BackendUnavailable, match="no index 99"):
        bb.get_backend(f"opencl:{platform}:99")
    with pytest.raises(bb.BackendUnavailable, match="must be an integer"):
        bb.get_backend(f"opencl:{platform}:first")


@pytest.mark.parametrize("prefix", ["", "opencl:"])
def test_environment_variable_picks_device(cl_backend, monkeypatch, prefix):
    _, platform, index = cl_backend.name.split(":")
    monkeypatch.setenv(ob.ENV_DEVICE, f"{prefix}{platform}:{index}")
    assert bb.get_backend("opencl").name == cl_backend.name
    monkeypatch.setenv(ob.ENV_DEVICE, "NoSuchPlatformAnywhere")
    with pytest.raises(bb.BackendUnavailable, match="NoSuchPlatformAnywhere"):
        bb.get_backend("opencl")
    assert bb.get_backend(cl_backend.name).name == cl_backend.name  # a name beats the variable


def test_missing_platform_says_how_to_install(monkeypatch):
    cl = pytest.importorskip("pyopencl")

    def no_platform():
        raise cl.LogicError("clGetPlatformIDs failed: PLATFORM_NOT_FOUND_KHR")

    for replacement in (no_platform, list):
        monkeypatch.setattr(cl, "get_platforms", replacement)
        with pytest.raises(bb.BackendUnavailable) as info:
            bb.get_backend("opencl")
        message = str(info.value)
        assert "pip install pocl-binary-distribution" in message
        assert "apt-get install pocl-opencl-icd" in message
        assert ob.device_names() == []
    assert "no OpenCL" in bb.available()["opencl"]


def test_missing_pyopencl_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyopencl", None)
    with pytest.raises(bb.BackendUnavailable, match="pip install pyopencl"):
        ob.OpenCLBackend()
    assert ob.device_names() == []


def test_fp64_request_on_device_without_it(monkeypatch):
    pytest.importorskip("pyopencl")

    class NoDouble:
        name, extensions = "a device without float64", "cl_khr_byte_addressable_store"

    monkeypatch.setattr(ob, "select_device", lambda cl, spec: (NoDouble(), "opencl:Fake:0"))
    with pytest.raises(bb.BackendUnavailable, match="no cl_khr_fp64"):
        ob.OpenCLBackend(fp64=True)


def test_pocl_that_does_not_know_the_cpu_says_what_to_install(cl_backend, monkeypatch):
    cl = pytest.importorskip("pyopencl")

    class OldLLVM:  # what PoCL 3.0 (LLVM 14) answers on a Zen 5 host
        def __init__(self, context, source):
            pass

        def build(self, options):
            raise cl.RuntimeError("clBuildProgram failed: error: unknown target CPU 'generic'")

    monkeypatch.setattr(cl, "Program", OldLLVM)
    context = ob._context(cl, cl_backend.device)
    with pytest.raises(bb.BackendUnavailable) as info:
        ob.program(cl, context, cl_backend.device, "fit.cl", ("-DUNSEEN_OPTION",))
    message = str(info.value)
    assert cl_backend.device.name.strip() in message
    assert "apt-get install pocl-opencl-icd" in message and "opencl:Portable:N" in message


# -- caches and buffers ----------------------------------------------------------------------


def test_programs_built_once_per_context(cl_backend, faces):
    config = bb.FitConfig(degree=(2, 3), patches=(3, 2))
    first = bb.fit(faces, config, backend=cl_backend)
    first.evaluate(32, ALL)
    built = dict(ob._PROGRAMS)
    other = ob.OpenCLBackend(cl_backend.name.removeprefix("opencl:"))
    assert other.context is cl_backend.context
    again = bb.fit(faces, config, backend=other)
    again.evaluate(48, ALL)
    assert ob._PROGRAMS.keys() == built.keys()
    assert all(ob._PROGRAMS[k] is built[k] for k in built)
    options = next(k for k in built if k[0] is cl_backend.context and k[1] == "fit.cl")[2]
    program = ob.program(cl_backend._cl, cl_backend.context, cl_backend.device, "fit.cl", options)
    assert program is built[(cl_backend.context, "fit.cl", options)]
    assert set(program.local) == {"fit_patches", "fit_shared"}
    handles = dict(cl_backend._kernels)
    bb.fit(faces, config, backend=cl_backend)
    assert all(cl_backend._kernels[k] is v for k, v in handles.items())  # kernel handles kept


def test_backends_on_one_device_run_in_parallel_threads(cl_backend, faces):
    """As the dispatcher's workers do: one backend per thread, sharing context and programs."""
    config = bb.FitConfig(patches=(3, 3))
    grid = bb.GridSpec(64)
    expected = bb.fit(faces, config, backend=cl_backend)
    expected_maps = cl_backend.evaluate(expected.nets, grid, ALL)
    backends = [ob.OpenCLBackend(cl_backend.name) for _ in range(3)]

    def work(backend):
        result = bb.fit(faces, config, backend=backend)
        return result.nets.nets, backend.evaluate(result.nets, grid, ALL)

    with ThreadPoolExecutor(len(backends)) as pool:
        for _ in range(2):  # each backend in one thread at a time
            for nets, maps in pool.map(work, backends):
                np.testing.assert_array_equal(nets, expected.nets.nets)
                np.testing.assert_array_equal(maps, expected_maps)


def test_chunks_reuse_buffers_and_agree(cl_backend, faces):
    config = bb.FitConfig(patches=(3, 3))
    nets = bb.fit(faces, config).nets
    grid = bb.GridSpec(40, 24)
    whole = cl_backend.evaluate(nets, grid, ALL)
    small = ob.OpenCLBackend(cl_backend.name, chunk_bytes=1)  # one face per chunk
    pieces = small.evaluate(nets, grid, ALL)
    buffers = dict(small._buffers)
    np.testing.assert_array_equal(small.evaluate(nets, grid, ALL), pieces)
    assert all(small._buffers[k] is v for k, v in buffers.items())
    np.testing.assert_array_equal(pieces, whole)
    resident = np.empty_like(whole)
    cl_backend._download(cl_backend.evaluate_device(nets, grid, ALL), resident)
    np.testing.assert_array_equal(resident, whole)
    uv = np.random.default_rng(0).random((faces.shape[0], 50, 2))
    np.testing.assert_array_equal(
        small.evaluate_points(nets, uv), cl_backend.evaluate_points(nets, uv)
    )
    for param in ("bbox", "canonical"):
        cfg = bb.FitConfig(param=param)
        np.testing.assert_array_equal(
            bb.fit(faces, cfg, backend=small).nets.nets,
            bb.fit(faces, cfg, backend=cl_backend).nets.nets,
        )


# -- accuracy against the reference ----------------------------------------------------------

# (param, blend, degree, patches, overlap, grid (H, W)): degrees 1..5, patch grids 1x1..6x6
SWEEP = [
    ("bbox", "smooth", (1, 1), (1, 1), 0.25, (64, 64)),
    ("bbox", "gaussian", (2, 2), (2, 2), 0.25, (48, 80)),
    ("bbox", "smooth", (3, 3), (4, 4), 0.25, (256, 256)),
    ("bbox", "gaussian", (4, 4), (3, 5), 0.5, (128, 128)),
    ("bbox", "smooth", (5, 5), (6, 6), 0.25, (512, 512)),
    ("bbox", "gaussian", (1, 5), (6, 1), 0.1, (96, 96)),
    ("bbox", "smooth", (5, 2), (2, 6), 1.0, (100, 60)),
    ("bbox", "gaussian", (3, 2), (5, 3), 0.25, (17, 31)),
    ("canonical", "smooth", (3, 3), (4, 4), 0.25, (128, 128)),
    ("canonical", "gaussian", (2, 3), (5, 5), 0.25, (160, 160)),
    ("canonical", "smooth", (5, 5), (6, 6), 0.5, (256, 256)),
    ("canonical", "gaussian", (1, 1), (1, 1), 0.25, (33, 33)),
    ("canonical", "smooth", (4, 1), (3, 2), 0.25, (512, 512)),
    ("canonical", "gaussian", (5, 4), (1, 6), 1.0, (75, 90)),
]


@pytest.mark.parametrize(
    "param, blend, degree, patches, overlap, shape",
    SWEEP,
    ids=[f"{c[0]}-{c[1]}-d{c[2][0]}{c[2][1]}-p{c[3][0]}x{c[3][1]}-{c[5][0]}" for c in SWEEP],
)
def test_accuracy_sweep(cl_backend, faces, param, blend, degree, patches, overlap, shape):
    config = bb.FitConfig(
        param=param, blend=blend, degree=degree, patches=patches, overlap=overlap, base="none"
    )  # kernels on whole faces: a displacement's nearly flat normals are float32-fragile
    data = faces[1:] if shape[0] * shape[1] > 200_000 else faces
    grid = bb.GridSpec(*shape)
    want_fit = bb.fit(data, config)
    got_fit = bb.fit(data, config, backend=cl_backend)
    want = reference.evaluate(want_fit.nets, grid, ALL)
    assert_close(cl_backend.evaluate(want_fit.nets, grid, ALL), want, ALL, EVAL_TOL)
    assert_close(got_fit.backend.evaluate(got_fit.nets, grid, ALL), want, ALL, FIT_TOL)
    np.testing.assert_array_equal(got_fit.nets.counts, want_fit.nets.counts)
    if param == "canonical":  # one float64 host solve for all faces
        np.testing.assert_allclose(got_fit.nets.cond, want_fit.nets.cond, rtol=1e-9)
    else:  # an on-device estimate from below
        assert np.all(got_fit.nets.cond <= want_fit.nets.cond * (1 + 1e-3))
        assert np.all(got_fit.nets.cond >= 0.5 * want_fit.nets.cond)
    extent = want_fit.extent[:, None]
    assert np.abs(got_fit.errors - want_fit.errors).max() / extent.min() < FIT_TOL
    points = want_fit.evaluate_points(want_fit.uv)
    spread = np.ptp(points.reshape(-1, 3), axis=0)
    got_points = cl_backend.evaluate_points(want_fit.nets, want_fit.uv)
    assert (np.abs(got_points - points).max(axis=(0, 1)) / spread).max() < EVAL_TOL


@pytest.mark.parametrize(
    "config",
    [bb.FitConfig(), bb.FitConfig(degree=5, patches=6), bb.FitConfig(degree=8, patches=2)],
    ids=["default", "d5-p6", "d8-p2"],
)
def test_float32_fit_path(cl_backend, faces, config):
    """Without float64: double-float sums, float32 Cholesky, one refinement step."""
    backend = ob.OpenCLBackend(cl_backend.name, fp64=False)
    grid = bb.GridSpec(96)
    channels = ("depth", "position", "normal", "mask")
    want = reference.evaluate(bb.fit(faces, config).nets, grid, channels)
    got = bb.fit(faces, config, backend=backend)
    assert_close(backend.evaluate(got.nets, grid, channels), want, channels, FIT_TOL)


def test_channel_order_mask_only_and_odd_grids(cl_backend, faces):
    nets = bb.fit(faces, bb.FitConfig(patches=(2, 3))).nets
    for channels in [("mask", "normal", "depth"), ("mask",), ("position", "depth")]:
        for grid in (bb.GridSpec(1), bb.GridSpec(7, 130)):
            want = reference.evaluate(nets, grid, channels)
            assert_close(cl_backend.evaluate(nets, grid, channels), want, channels, EVAL_TOL)
    assert cl_backend.evaluate(nets, bb.GridSpec(8), ("mask",)).max() == 1.0
    empty = bb.ControlNets(nets.config, nets.nets[:0], nets.counts[:0], nets.cond[:0], nets.outline)
    assert cl_backend.evaluate(empty, bb.GridSpec(8), ALL).shape == (0, 8, 8, 8)
    bare = bb.ControlNets(nets.config, nets.nets, nets.counts, nets.cond)
    with pytest.raises(ValueError, match="outline"):
        cl_backend.evaluate(bare, bb.GridSpec(8), ("mask",))


@pytest.mark.parametrize("param", ["bbox", "canonical"])
def test_weights_per_face_and_shared(cl_backend, faces, rng, param):
    config = bb.FitConfig(param=param)
    grid = bb.GridSpec(64)
    for weights in (rng.random(faces.shape[1]) > 0.2, rng.random(faces.shape[:2]) > 0.3):
        weights = weights.astype(np.float64)
        want = bb.fit(faces, config, weights=weights)
        got = bb.fit(faces, config, backend=cl_backend, weights=weights)
        expected = reference.evaluate(want.nets, grid, ALL)
        assert_close(cl_backend.evaluate(got.nets, grid, ALL), expected, ALL, FIT_TOL)
        np.testing.assert_array_equal(got.nets.counts, want.nets.counts)


def test_given_uv_other_landmark_sets(cl_backend, rng):
    """param='given' with 200 landmarks: per-face uv and a convex-hull outline."""
    uv = rng.random((3, 200, 2))
    height = np.sin(3 * uv[..., 0]) * np.cos(2 * uv[..., 1])
    landmarks = np.concatenate([uv * [1, -1], height[..., None]], axis=-1) * 0.3 + 0.5
    config = bb.FitConfig(param="given", degree=(2, 3), patches=(3, 3))
    want = bb.fit(landmarks, config, uv=uv)
    got = bb.fit(landmarks, config, backend=cl_backend, uv=uv)
    grid = bb.GridSpec(50, 70)
    expected = reference.evaluate(want.nets, grid, ALL)
    assert_close(cl_backend.evaluate(got.nets, grid, ALL), expected, ALL, FIT_TOL)
    np.testing.assert_allclose(got.rmse, want.rmse, rtol=1e-4)


# -- against Warp on the CPU -----------------------------------------------------------------


@pytest.mark.parametrize("param", ["bbox", "canonical"])
def test_agrees_with_warp_cpu(cl_backend, faces, param):
    try:
        warp = bb.get_backend("warp-cpu")
    except bb.BackendUnavailable as exc:
        unavailable(exc)
    config = bb.FitConfig(param=param, degree=(3, 4), patches=(4, 3), blend="smooth", base="none")
    grid = bb.GridSpec(128, 96)
    nets = bb.fit(faces, config).nets
    warp_maps = np.asarray(warp.evaluate(nets, grid, ALL))
    assert_close(cl_backend.evaluate(nets, grid, ALL), warp_maps, ALL, EVAL_TOL)
    on_warp = bb.fit(faces, config, backend=warp)
    on_cl = bb.fit(faces, config, backend=cl_backend)
    assert_close(
        cl_backend.evaluate(on_cl.nets, grid, ALL),
        np.asarray(warp.evaluate(on_warp.nets, grid, ALL)),
        ALL,
        FIT_TOL,
    )
    np.testing.assert_allclose(on_cl.rmse, on_warp.rmse, rtol=1e-3)


def test_two_platforms_of_one_name_get_distinct_device_names(monkeypatch):
    """Two installed copies of one driver (two PoCL ICDs, as on the GPU host) stay apart."""
    from types import SimpleNamespace

    monkeypatch.setattr(ob, "_compiles", lambda cl, device: True)  # fake devices

    def platform(name, count):
        plat = SimpleNamespace(name=name)
        devices = [SimpleNamespace(platform=plat, type=2, name=f"d{i}") for i in range(count)]
        plat.get_devices = lambda: devices
        return plat

    pocl_a, pocl_b = (
        platform("Portable Computing Language", 1),
        platform("Portable Computing Language", 2),
    )
    fake = SimpleNamespace(
        get_platforms=lambda: [pocl_a, platform("NVIDIA CUDA", 1), pocl_b],
        Error=RuntimeError,
        device_type=SimpleNamespace(GPU=4),
    )
    named = [name for name, _ in ob._named(ob._devices(fake))]
    assert named == [
        "opencl:Portable:0",
        "opencl:NVIDIA:0",
        "opencl:Portable:1",
        "opencl:Portable:2",
    ]
    device, name = ob.select_device(fake, "opencl:Portable:2")
    assert name == "opencl:Portable:2" and device is pocl_b.get_devices()[1]
    with pytest.raises(ob.BackendUnavailable, match="has 3 device"):
        ob.select_device(fake, "Portable:3")


@pytest.mark.parametrize(
    "degree, patches, size",
    [
        ((3, 3), (4, 4), (1000, 4)),
        ((1, 1), (1, 1), (13, 8)),
        ((2, 4), (8, 8), (1, 4)),
        ((5, 5), (2, 3), (40, 36)),
    ],
)
def test_dense_depth_matches_the_grid_kernel_and_the_reference(
    cl_backend, monkeypatch, degree, patches, size
):
    """evaluate_dense (depth and depth + mask, W a multiple of 4) sums in evaluate_grid's order
    and tests the outline alike: the same bits."""
    config = bb.FitConfig(degree=degree, patches=patches)
    grid = bb.GridSpec(*size)
    result = bb.fit(synthetic_faces(3, seed=7), config, backend="numpy")
    nets = result.nets
    for channels in (("depth",), ("depth", "mask")):
        monkeypatch.setattr(cl_backend, "evaluation", "auto")
        dense = cl_backend.evaluate(nets, grid, channels)
        monkeypatch.setattr(cl_backend, "evaluation", "grid")
        np.testing.assert_array_equal(cl_backend.evaluate(nets, grid, channels), dense)
        want = reference.evaluate(nets, grid, channels)
        assert np.abs(dense[..., 0] - want[..., 0]).max() <= EVAL_TOL * max(np.ptp(want), 1.0)


def test_a_device_that_cannot_compile_is_skipped_or_refused(monkeypatch):
    cl = pytest.importorskip("pyopencl")

    class Fake:
        type = cl.device_type.CPU

        def __init__(self, name):
            self.name = name
            self.platform = type("Platform", (), {"name": name, "version": "PoCL 3.0 LLVM 14"})

    old, new = Fake("Old PoCL"), Fake("New PoCL")
    monkeypatch.setattr(ob, "_devices", lambda cl: [("Old PoCL", [old]), ("New PoCL", [new])])
    monkeypatch.setattr(ob, "_compiles", lambda cl, device: device is new)
    assert ob.select_device(cl, None) == (new, "opencl:New:0")
    assert ob.select_device(cl, "New") == (new, "opencl:New:0")
    with pytest.raises(bb.BackendUnavailable, match="'Old PoCL' cannot compile kernels"):
        ob.select_device(cl, "Old")  # asked for by name: refused at once, with the fix
    monkeypatch.setattr(ob, "_compiles", lambda cl, device: False)
    with pytest.raises(bb.BackendUnavailable, match="'Old PoCL' cannot compile kernels"):
        ob.select_device(cl, None)
