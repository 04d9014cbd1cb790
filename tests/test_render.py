"""Image-aligned maps of the canonical-base surface (FitConfig(param="bbox", base="canonical")):
the z-buffer rasteriser (bezier_batch.render) by its properties, and the mode through the API,
every backend, the store, the manifest and the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import bezier_batch as bb
from bezier_batch import render, surface
from bezier_batch.cli import main

RENDERED = bb.FitConfig(param="bbox", base="canonical")
BOX = np.array([[-1.0, -1.0, 1.0, 1.0]])


def sheet(size: int, x, y, z) -> np.ndarray:
    """(1, size, size, 3) vertices x(s, t), y(s, t), z(s, t) over s, t in [0, 1]."""
    s, t = np.meshgrid(np.linspace(0, 1, size), np.linspace(0, 1, size))
    return np.stack(np.broadcast_arrays(x(s, t), y(s, t), z(s, t)), axis=-1)[None]


def rendered_values(vertices, grid, valid=None):
    valid = np.ones(vertices.shape[1:3], bool) if valid is None else valid
    covered, index, weight = render.rasterise(vertices, valid, BOX, grid)
    return covered[0], render.interpolate(vertices.reshape(1, -1, 3), index, weight)[0]


def pixel_xy(grid: bb.GridSpec) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) x and y of the pixel centres in BOX."""
    u, v = grid.axes()
    return np.broadcast_arrays(2 * u[None, :] - 1, 2 * v[:, None] - 1)


@settings(max_examples=25, deadline=None)
@given(st.floats(-3, 3), st.floats(-3, 3), st.floats(-1, 1), st.integers(5, 40), st.integers(4, 30))
def test_a_plane_renders_exactly(a, b, c, size, pixels):
    """Linear interpolation reproduces a plane: every pixel centre inside the tessellated
    square gets a x + b y + c and its own x, y, whatever the tessellation's size."""
    vertices = sheet(size, lambda s, t: 1.8 * s - 0.9, lambda s, t: 1.8 * t - 0.9, lambda s, t: 0)
    vertices[..., 2] = a * vertices[..., 0] + b * vertices[..., 1] + c
    grid = bb.GridSpec(pixels, pixels + 3)
    covered, values = rendered_values(vertices, grid)
    x, y = pixel_xy(grid)
    inside = (np.abs(x) < 0.9 - 1e-9) & (np.abs(y) < 0.9 - 1e-9)
    outside = (np.abs(x) > 0.9 + 1e-9) | (np.abs(y) > 0.9 + 1e-9)
    assert covered[inside].all() and not covered[outside].any()
    np.testing.assert_allclose(values[covered, 0], x[covered], atol=1e-12)
    np.testing.assert_allclose(values[covered, 1], y[covered], atol=1e-12)
    np.testing.assert_allclose(values[covered, 2], (a * x + b * y + c)[covered], atol=1e-12)


def test_the_front_most_sheet_wins():
    """A surface folded over itself: x = |2s - 1| brings both halves over each pixel; the half
    with the larger z (toward the viewer) is the one rendered."""
    vertices = sheet(
        41, lambda s, t: np.abs(2 * s - 1), lambda s, t: 2 * t - 1, lambda s, t: 2 * s - 1
    )
    grid = bb.GridSpec(32)
    covered, values = rendered_values(vertices, grid)
    x, _ = pixel_xy(grid)
    assert covered[:, x[0] > 0].all() and not covered[:, x[0] < 0].any()
    np.testing.assert_allclose(values[covered, 2], x[covered], atol=1e-12)  # z = +x, not -x
    flipped = vertices.copy()
    flipped[..., 2] *= -1  # now the other half is in front: z = -(2s - 1) >= 0 where s < 1/2
    covered, values = rendered_values(flipped, grid)
    np.testing.assert_allclose(values[covered, 2], x[covered], atol=1e-12)


def test_only_whole_valid_quads_are_triangles():
    valid = np.zeros((6, 7), bool)
    valid[1:4, 2:6] = True  # 2 x 3 whole quads
    valid[5, 0] = True  # a lone vertex: no quad
    tris = render.triangles(valid)
    assert tris.shape == (12, 3)
    assert valid.reshape(-1)[tris].all()
    assert len({tuple(sorted(t)) for t in tris}) == 12


def test_large_triangles_are_rasterised_too():
    """A coarse tessellation (triangles spanning many pixels, past ``render.SPANS``) covers the
    same pixels as a fine one of the same plane."""
    plane = (lambda s, t: 1.8 * s - 0.9, lambda s, t: 1.8 * t - 0.9, lambda s, t: s + t)
    grid = bb.GridSpec(200)
    coarse, values = rendered_values(sheet(2, *plane), grid)
    fine, _ = rendered_values(sheet(60, *plane), grid)
    np.testing.assert_array_equal(coarse, fine)
    x, y = pixel_xy(grid)
    np.testing.assert_allclose(values[coarse, 2], ((x + y) / 1.8 + 1)[coarse], atol=1e-12)


def test_the_mode_defaults_and_refusals():
    assert RENDERED.rendered and RENDERED.fit == "coupled" and RENDERED.smoothness == "cv"
    assert not bb.FitConfig().rendered and not bb.FitConfig(param="canonical").rendered
    with pytest.raises(bb.ConfigError, match="param='canonical' or 'bbox'"):
        bb.FitConfig(param="given", base="canonical")


def test_the_fit_is_the_canonical_base_fit(real_face):
    """The surface is fitted over the canonical UV exactly as param='canonical' fits it; only
    the maps' domain (the x-y box) differs."""
    got = bb.fit(real_face, RENDERED)
    want = bb.fit(real_face, bb.FitConfig(param="canonical"))
    np.testing.assert_array_equal(got.nets.nets, want.nets.nets)
    np.testing.assert_array_equal(got.errors, want.errors)
    lo, hi = bb.params.bounds(got.points)
    np.testing.assert_array_equal(got.nets.box, np.concatenate([lo, hi], 1))
    assert got.metrics(0)["box"] == got.nets.box[0].tolist()


def test_the_canonical_face_renders_through_its_landmarks():
    """The canonical face fits itself (displacement 0), so its rendered depth at each
    landmark's x, y is the landmark's z, up to the tessellation's linear pieces, unless the
    landmark is hidden behind the surface (the lips' inner edges): never in front of it."""
    face = bb.params.canonical_landmarks()
    result = bb.fit(face, RENDERED)
    grid = bb.GridSpec(512)
    maps = result.evaluate(grid, "depth,mask")
    col, row = render.pixel_coordinates(result.points[0], result.nets.box[0], grid).T
    r, c = np.clip(np.rint([row, col]).astype(int), 0, 511)
    inside = (maps["mask"][0, r, c] > 0) & (np.hypot(row - r, col - c) < 0.2)
    assert inside.sum() > 20
    error = (maps["depth"][0, r, c] - result.points[0, :, 2])[inside] / result.extent[0]
    assert error.min() > -1e-3  # a landmark on the surface is never in front of the rendering
    assert np.median(np.abs(error)) < 2e-4 and np.mean(np.abs(error) < 1e-3) > 0.9


def test_rendered_maps_follow_the_bbox_maps(real_face):
    """The same face's paper-style bbox fit and the rendered canonical-base fit agree on where
    the face is (mask) and, roughly, on its depth; position is the pixel's x, y and the depth."""
    grid = bb.GridSpec(96)
    got = bb.fit(real_face, RENDERED).evaluate(grid, "depth,mask,position,normal")
    want = bb.fit(real_face).evaluate(grid, "depth,mask")
    assert np.mean((got["mask"] > 0) == (want["mask"] > 0)) > 0.99
    both = (got["mask"] > 0) & (want["mask"] > 0)
    extent = 0.2  # the astronaut's x-y extent, prepared units
    assert np.median(np.abs(got["depth"] - want["depth"])[both]) < 0.03 * extent
    result = bb.fit(real_face, RENDERED)
    x, y = pixel_xy(grid)
    box = result.nets.box[0]
    inside = got["mask"][0] > 0
    np.testing.assert_allclose(
        got["position"][0, inside, 0], (box[0] + (x + 1) / 2 * (box[2] - box[0]))[inside], atol=1e-9
    )
    np.testing.assert_allclose(
        got["position"][0, inside, 1], (box[1] + (y + 1) / 2 * (box[3] - box[1]))[inside], atol=1e-9
    )
    np.testing.assert_array_equal(got["position"][..., 2], got["depth"])
    normal = got["normal"][0, inside]
    np.testing.assert_allclose(np.linalg.norm(normal, axis=-1), 1.0, atol=1e-9)
    assert np.median(normal[:, 2]) > 0.5


def test_rendered_uncertainty_grows_where_the_surface_is_steep(real_face):
    """sigma of the rendered depth = the canonical fit's sigma / |n_z|: never smaller, much
    larger on the face's sides; the map interpolates it."""
    rendered = bb.fit(real_face, RENDERED)
    canonical = bb.fit(real_face, bb.FitConfig(param="canonical"))
    uv = rendered.uv
    ratio = rendered.uncertainty_points(uv) / canonical.uncertainty_points(uv)
    normal_z = np.abs(surface.normal_points(rendered.nets, uv)[..., 2])
    np.testing.assert_allclose(ratio, 1 / np.maximum(normal_z, bb.api.MIN_NORMAL_Z), rtol=1e-12)
    assert ratio.min() >= 1 and ratio.max() > 2
    maps = rendered.evaluate(64, "uncertainty,mask")
    assert (maps["uncertainty"][maps["mask"] > 0] > 0).all()


@pytest.mark.parametrize(
    "channels",
    ["depth,position,normal,mask", "mask,depth", "depth,uncertainty,normal,mask"],
    ids=["device", "depth-mask", "host"],
)
def test_rendered_maps_match_the_reference_on_every_backend(backend, real_face, rng, channels):
    """Every backend's rendered maps are the reference's; Warp renders depth, mask, position
    and normal on its device (``render_maps``), and with uncertainty composes on the host and
    rasterises with its kernels, as OpenCL does; device=True leaves the same maps on the
    device."""
    faces = real_face + rng.normal(0.0, 1e-3, (2, *real_face.shape))
    want = bb.fit(faces, RENDERED)
    got = bb.fit(faces, RENDERED, backend=backend)
    np.testing.assert_allclose(got.nets.box, want.nets.box)
    got_maps, want_maps = got.evaluate(64, channels), want.evaluate(64, channels)
    if hasattr(backend, "device_maps"):
        on_device = got.evaluate(64, channels, device=True)
        for name, values in got_maps.items():
            kept = np.from_dlpack(on_device[name])  # the backend's dtype
            np.testing.assert_array_equal(kept, values.astype(kept.dtype))
    mask = (got_maps["mask"] > 0) & (want_maps["mask"] > 0)
    assert np.mean((got_maps["mask"] > 0) == (want_maps["mask"] > 0)) > 0.995
    for name in set(want_maps) - {"mask"}:
        scale = np.abs(want_maps[name][mask]).max()
        difference = np.abs(got_maps[name] - want_maps[name])[mask]
        assert np.quantile(difference, 0.99) <= 2e-4 * scale, name


def test_rendered_fits_go_through_the_cli_the_store_and_exr(tmp_path, real_face):
    """``fit --base canonical`` (bbox): EXR depth maps that say how they were made, a store
    that keeps each face's box and decodes the same maps from the nets, the box in the
    manifest."""
    import OpenEXR

    faces = np.stack([real_face, real_face + 1e-3])
    np.save(tmp_path / "faces.npy", faces)
    out = tmp_path / "out"
    argv = [
        "fit",
        str(tmp_path / "faces.npy"),
        "-o",
        str(out),
        "--base",
        "canonical",
        "--grid",
        "48",
        "--outputs",
        "exr,zarr",
        "--channels",
        "depth,mask",
        "-q",
    ]
    assert main(argv) == 0
    rows = [json.loads(line) for line in (out / "manifest.jsonl").read_text().splitlines()]
    result = bb.fit(faces, RENDERED)
    for row, box in zip(rows, result.nets.box, strict=True):
        assert row["status"] == "ok"
        np.testing.assert_allclose(row["box"], box)
    with OpenEXR.File(str(out / rows[0]["files"][0]), separate_channels=True) as exr:  # half
        assert "rendered over the face's x-y box" in exr.header()["bezierbatch:frame"]
        depth = exr.channels()["Y"].pixels
    want = result.evaluate(48, "depth,mask")
    inside = want["mask"][0] > 0
    np.testing.assert_allclose(depth[inside], want["depth"][0][inside], rtol=1e-3, atol=1e-6)
    store = bb.open_store(out / "faces.zarr")
    np.testing.assert_allclose(store.nets(slice(None)).box, result.nets.box)
    stored = store.maps(slice(None), "depth,mask")
    decoded = store.evaluate(slice(None), channels="depth,mask")
    np.testing.assert_array_equal(stored["mask"], decoded["mask"])
    assert np.abs(stored["depth"] - decoded["depth"]).max() < 1e-3 * result.extent.max()


def test_rendered_maps_stream_on_the_device(tmp_path, real_face):
    """``bb.stream`` and ``evaluate(device=True)`` give the rendered maps too (host-rendered,
    then left on the backend's device), from landmarks and from a store's nets."""
    faces = np.stack([real_face, real_face + 1e-3, real_face - 1e-3])
    want = bb.fit(faces, RENDERED).evaluate(32, "depth,mask")
    device = bb.fit(faces, RENDERED).evaluate(32, "depth,mask", device=True)
    np.testing.assert_array_equal(np.from_dlpack(device["depth"]), want["depth"])
    with bb.stream(faces, 2, 32, "depth,mask", "numpy", config=RENDERED) as batches:
        depth = np.concatenate([np.from_dlpack(b.maps["depth"]) for b in batches])
    np.testing.assert_allclose(depth, want["depth"], atol=1e-12)
    out = tmp_path / "out"
    np.save(tmp_path / "faces.npy", faces)
    argv = [
        "fit", str(tmp_path / "faces.npy"), "-o", str(out), "--base", "canonical",
        "--grid", "32", "--outputs", "zarr", "--channels", "none", "-q",
    ]  # fmt: skip
    assert main(argv) == 0
    with bb.stream(out / "faces.zarr", 3, 32, "depth,mask", "numpy") as batches:
        (batch,) = list(batches)
    inside = want["mask"] > 0
    np.testing.assert_array_equal(np.from_dlpack(batch.maps["mask"]) > 0, inside)
    got = np.from_dlpack(batch.maps["depth"])
    assert np.abs(got - want["depth"])[inside].max() < 1e-4


def test_device_rasterisers_are_the_reference(backend, rng):
    """A backend's own rasteriser (Warp's and OpenCL's kernels; numpy is the reference)
    covers the reference's pixels and gives its values in float32, on a wavy surface that
    folds over itself (so the z-buffer decides) with invalid vertices (holes)."""
    if not hasattr(backend, "rasterise"):
        pytest.skip(f"{backend.name} renders with the NumPy reference")
    size = 50
    s, t = np.meshgrid(np.linspace(0, 1, size), np.linspace(0, 1, size))
    wave = rng.normal(0, 0.05, 4)
    x = 1.6 * s - 0.8 + 0.3 * np.sin(7 * t + wave[0]) * np.sin(5 * s)  # folds along x
    y = 1.6 * t - 0.8 + wave[1] * np.cos(4 * s)
    z = np.sin(3 * s + wave[2]) * np.cos(2 * t) + wave[3]
    vertices = np.stack([x, y, z], -1)[None].repeat(2, axis=0)
    vertices[1, ..., 2] *= -1  # the second face: the other sheet in front
    valid = rng.random((size, size)) > 0.02
    box = np.array([[-1.0, -1.0, 1.0, 1.0], [-0.9, -1.1, 1.2, 0.8]])
    grid = bb.GridSpec(70, 60)
    want = render.rasterise(vertices, valid, box, grid)
    got = backend.rasterise(vertices, valid, box, grid)
    assert np.mean(got[0] == want[0]) > 0.995  # only pixel centres on an edge may differ
    both = got[0] & want[0]
    flat = vertices.reshape(2, -1, 3)
    values = [render.interpolate(flat, *found[1:])[both] for found in (got, want)]
    assert np.quantile(np.abs(values[0] - values[1]), 0.99) < 1e-5
