"""Warp-only behaviour: device selection, errors, device-resident buffers, chunking."""

from __future__ import annotations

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
    faces = np.stack([real_face, real_face * 0.9, real_face * 1.2])
    result = bb.fit(faces, bb.FitConfig(param="canonical"), backend=cpu)
    grid = bb.GridSpec(20, 30)
    whole = cpu.evaluate(result.nets, grid, BACKEND_CHANNELS)
    monkeypatch.setattr(warp_backend, "ROWS_BUDGET", 1)  # one face per launch
    np.testing.assert_array_equal(cpu.evaluate(result.nets, grid, BACKEND_CHANNELS), whole)
    monkeypatch.setattr(cpu, "span", 1)  # the GPU's threads: one column of 3 rows each
    monkeypatch.setattr(cpu, "rows_per_thread", 3)
    np.testing.assert_array_equal(cpu.evaluate(result.nets, grid, BACKEND_CHANNELS), whole)
    monkeypatch.setattr(cpu, "span", 4)  # strided columns, several a thread
    np.testing.assert_array_equal(cpu.evaluate(result.nets, grid, BACKEND_CHANNELS), whole)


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
