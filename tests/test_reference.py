"""The reference's mathematics, tested by its properties."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import bezier_batch as bb
from bezier_batch import params
from bezier_batch import reference as ref

unit = st.floats(0.0, 1.0, allow_nan=False)


@given(n=st.integers(0, 8), t=st.lists(unit, min_size=1, max_size=20))
def test_bernstein_partition_of_unity(n, t):
    basis = ref.bernstein(n, np.array(t))
    assert np.all(basis >= 0)
    np.testing.assert_allclose(basis.sum(-1), 1.0, rtol=0, atol=1e-13)


@given(n=st.integers(1, 8), t=st.floats(0.01, 0.99))
def test_bernstein_derivative_matches_finite_difference(n, t):
    h = 1e-6
    numeric = (ref.bernstein(n, t + h) - ref.bernstein(n, t - h)) / (2 * h)
    np.testing.assert_allclose(ref.bernstein_derivative(n, t), numeric, atol=1e-6)
    assert abs(ref.bernstein_derivative(n, t).sum()) < 1e-12


def polynomial_surface(coeffs, uv):
    """x, y, z = polynomials sum_ij coeffs[i, j] u^i v^j at (N, 2) uv: (N, 3)."""
    p, q = coeffs.shape[0] - 1, coeffs.shape[1] - 1
    powers_u = uv[:, 0:1] ** np.arange(p + 1)
    powers_v = uv[:, 1:2] ** np.arange(q + 1)
    return np.einsum("ni,nj,ijd->nd", powers_u, powers_v, coeffs)


@settings(max_examples=15, deadline=None)
@given(
    p=st.integers(1, 5),
    q=st.integers(1, 5),
    rows=st.integers(1, 4),
    cols=st.integers(1, 4),
    blend=st.sampled_from(["smooth", "gaussian"]),
    seed=st.integers(0, 2**31),
)
def test_polynomials_of_the_fitted_degree_are_reproduced(p, q, rows, cols, blend, seed):
    rng = np.random.default_rng(seed)
    uv = rng.uniform(0, 1, (3000, 2))
    config = bb.FitConfig(
        patches=(rows, cols), degree=(p, q), blend=blend, ridge=1e-15, smoothness=0.0, param="given"
    )
    coeffs = rng.normal(size=(p + 1, q + 1, 3))
    nets = ref.fit(uv, polynomial_surface(coeffs, uv)[None], config)
    probe = rng.uniform(0, 1, (500, 2))
    truth = polynomial_surface(coeffs, probe)
    error = np.abs(ref.evaluate_points(nets, probe)[0] - truth).max()
    assert error <= 1e-9 * np.ptp(truth), error  # relative to the surface's range


def test_fit_is_affine_equivariant(rng):
    uv = rng.uniform(0, 1, (800, 2))
    points = rng.normal(size=(2, 800, 3))
    matrix, shift = rng.normal(size=(3, 3)), rng.normal(size=3)
    default = bb.FitConfig(param="given")
    plain = bb.FitConfig(param="given", ridge=1e-13)
    # Linear maps commute with the regularised fit; translations too once ridge is negligible.
    linear = ref.fit(uv, points @ matrix.T, default).nets
    np.testing.assert_allclose(linear, ref.fit(uv, points, default).nets @ matrix.T, atol=1e-10)
    affine = ref.fit(uv, points @ matrix.T + shift, plain).nets
    np.testing.assert_allclose(
        affine, ref.fit(uv, points, plain).nets @ matrix.T + shift, atol=1e-8
    )


def test_pipeline_is_invariant_to_image_translation_and_scale(real_face):
    moved = real_face * 1.7 + np.array([0.1, -0.2, 0.05])
    a, b = bb.fit(real_face), bb.fit(moved)
    np.testing.assert_allclose(b.nets.nets, 1.7 * a.nets.nets, atol=1e-10)
    np.testing.assert_allclose(b.rmse, 1.7 * a.rmse, rtol=1e-9)
    normalised = bb.fit(moved, bb.FitConfig(normalise="interocular"))
    np.testing.assert_allclose(
        normalised.rmse, bb.fit(real_face, bb.FitConfig(normalise="interocular")).rmse, rtol=1e-9
    )


def test_duplicating_every_landmark_changes_nothing(rng):
    """The regularisers scale with the landmark count: 468 or 4,680 landmarks, one default."""
    uv = rng.uniform(0, 1, (468, 2))
    points = rng.normal(size=(1, 468, 3))
    config = bb.FitConfig(param="given", ridge=1e-3, smoothness=1e-2)
    once = ref.fit(uv, points, config).nets
    tenfold = ref.fit(np.tile(uv, (10, 1)), np.tile(points, (1, 10, 1)), config).nets
    np.testing.assert_allclose(tenfold, once, atol=1e-10)


def test_paper_mode_is_plain_least_squares_with_gaussian_blend():
    paper = bb.FitConfig.paper()
    assert (paper.blend, paper.smoothness) == ("gaussian", 0.0)
    assert 0 < paper.ridge <= 1e-9
    s = np.array([-0.01, 0.0, 0.5, 1.0, 1.01])
    weight, _ = ref.blend_factor(s, paper)
    assert weight[0] == weight[-1] == 0.0 and weight[1] > 0.1  # cut off: a jump at the border
    smooth, slope = ref.blend_factor(s, bb.FitConfig())
    np.testing.assert_allclose([smooth[1], smooth[3], slope[1], slope[3]], 0.0, atol=1e-15)


def max_jump(nets, count):
    """Largest |S(u_i+1) - S(u_i)| and |S_u(u_i+1) - S_u(u_i)| along v = 0.43 across [0, 1]."""
    u = (np.arange(count) + 0.5) / count
    line = np.column_stack([u, np.full(count, 0.43)])
    surface, (s_u, _) = ref.evaluate_points(nets, line, derivatives=True)
    return np.abs(np.diff(surface[0], axis=0)).max(), np.abs(np.diff(s_u[0], axis=0)).max()


@pytest.mark.parametrize("count", [4000])
def test_smooth_blend_is_c1_and_gaussian_has_seams(real_face, count):
    noisy = real_face + np.random.default_rng(1).normal(0, 2e-3, real_face.shape)
    smooth = bb.fit(noisy, bb.FitConfig(patches=(4, 5), smoothness=0.0)).nets
    value_1, slope_1 = max_jump(smooth, count)
    value_2, slope_2 = max_jump(smooth, 2 * count)
    assert value_2 < 0.6 * value_1  # jumps shrink with the spacing: continuous
    assert slope_2 < 0.6 * slope_1  # and so do jumps of the derivative: C1
    gaussian = bb.fit(noisy, bb.FitConfig.paper(patches=(4, 5))).nets
    seam_1, _ = max_jump(gaussian, count)
    seam_2, _ = max_jump(gaussian, 2 * count)
    assert seam_2 > 0.8 * seam_1  # a jump that does not shrink: a seam
    assert seam_2 > 5 * value_2


def test_sparse_and_empty_patches_stay_finite(rng):
    uv = rng.uniform(0.0, 0.2, (7, 2))  # every landmark in one corner
    points = rng.normal(size=(1, 7, 3))
    config = bb.FitConfig(patches=(6, 6), param="given")
    nets = ref.fit(uv, points, config)
    assert np.isfinite(nets.nets).all() and np.isfinite(nets.cond).all()
    assert nets.counts.min() == 0 and nets.counts.max() <= 7
    full = bb.fit(points[0], config, uv=uv)
    maps = full.evaluate(64, "all")
    assert all(np.isfinite(m).all() for m in maps.values())


def test_grid_evaluation_equals_point_evaluation_at_pixel_centres(real_face):
    result = bb.fit(real_face, bb.FitConfig(degree=(3, 4), patches=(3, 5)))
    grid = bb.GridSpec(12, 17)
    maps = result.evaluate(grid, "position,normal")
    u, v = grid.axes()
    uu, vv = np.meshgrid(u, v)
    centres = np.column_stack([uu.ravel(), vv.ravel()])
    surface, (s_u, s_v) = ref.evaluate_points(result.nets, centres, derivatives=True)
    np.testing.assert_allclose(maps["position"][0].reshape(-1, 3), surface[0], atol=1e-12)
    np.testing.assert_allclose(
        maps["normal"][0].reshape(-1, 3), ref.unit_normals(s_u, s_v)[0], atol=1e-12
    )
    assert v[0] > v[-1]  # row 0 is the top of the face


def test_derivatives_match_finite_differences(real_face, rng):
    nets = bb.fit(real_face).nets
    probe = rng.uniform(0.1, 0.9, (50, 2))
    _, (s_u, s_v) = ref.evaluate_points(nets, probe, derivatives=True)
    h = 1e-6
    for axis, analytic in ((0, s_u), (1, s_v)):
        step = np.zeros(2)
        step[axis] = h
        numeric = (
            ref.evaluate_points(nets, probe + step) - ref.evaluate_points(nets, probe - step)
        ) / (2 * h)
        np.testing.assert_allclose(analytic, numeric, atol=1e-5 * np.abs(numeric).max())


def test_normals_of_a_plane(rng):
    uv = rng.uniform(0, 1, (500, 2))
    # image coordinates: y runs down and z away from the camera; v is up like prepared y.
    points = np.column_stack([uv[:, 0], 1 - uv[:, 1], -(0.3 * uv[:, 0] - 0.2 * uv[:, 1])])
    result = bb.fit(points, bb.FitConfig(param="given"), uv=uv)
    normal = result.evaluate(16, "normal")["normal"][0]
    expected = np.array([-0.3, 0.2, 1.0]) / np.linalg.norm([-0.3, 0.2, 1.0])
    np.testing.assert_allclose(
        normal.reshape(-1, 3), np.broadcast_to(expected, (256, 3)), atol=1e-6
    )
    np.testing.assert_allclose(np.linalg.norm(normal, axis=-1), 1.0, atol=1e-12)


def test_rmse_is_the_papers_equation_4(real_face):
    result = bb.fit(real_face)
    fitted = result.evaluate_points(result.uv)
    expected = np.sqrt(np.mean(np.sum((fitted - result.points) ** 2, axis=-1), axis=1))
    np.testing.assert_allclose(result.rmse, expected, rtol=1e-12)
    assert result.max_error[0] >= result.rmse[0] > 0


def test_holdout_leaves_every_landmark_out_once(real_face):
    config = bb.FitConfig()
    held = bb.holdout_rmse(real_face, config, folds=5)
    fitted = bb.fit(real_face, config).rmse
    assert held.shape == (1,) and held[0] > fitted[0]
    weights = np.ones(468)
    weights[:100] = 0
    partial = bb.fit(real_face, config, weights=weights)
    assert partial.errors[0, :100].mean() > partial.errors[0, 100:].mean()


def test_mask_is_the_face_outline(real_face):
    for param in ("bbox", "canonical"):
        result = bb.fit(real_face, bb.FitConfig(param=param))
        mask = result.evaluate(128, "mask")["mask"][0]
        assert set(np.unique(mask)) == {0.0, 1.0}
        assert mask[0, 0] == mask[-1, -1] == 0.0  # corners are outside the face oval
        uv = result.uv if result.uv.ndim == 2 else result.uv[0]
        col = np.clip((uv[:, 0] * 128).astype(int), 0, 127)
        row = np.clip(((1 - uv[:, 1]) * 128).astype(int), 0, 127)
        assert mask[row, col].mean() > 0.9  # landmarks lie inside (the oval's own on its edge)


def test_outline_is_the_face_oval():
    loop = params.outline_indices()
    assert len(loop) == 36 and {10, 152, 234, 454} <= set(loop.tolist())


def test_canonical_parameterisation_is_shared_and_uses_the_model_uv(real_face):
    result = bb.fit(np.stack([real_face, real_face * 1.1]), bb.FitConfig(param="canonical"))
    assert result.uv.shape == (468, 2)
    np.testing.assert_allclose(result.uv[0], [0.499977, 1 - 0.652534])


def test_iris_landmarks_are_ignored(real_face):
    iris = np.concatenate([real_face, real_face[:10] + 0.01])
    np.testing.assert_allclose(bb.fit(iris).nets.nets, bb.fit(real_face).nets.nets)


@pytest.mark.parametrize("normalise", ["none", "bbox", "interocular"])
def test_normalisation_is_recorded(real_face, normalise):
    result = bb.fit(real_face, bb.FitConfig(normalise=normalise))
    metrics = result.metrics(0)
    assert metrics["normalise"] == normalise
    if normalise == "bbox":
        assert abs(result.extent[0] - 1.0) < 1e-12
    if normalise == "interocular":
        a, b = params.EYE_CORNERS
        assert abs(np.linalg.norm(result.points[0, a] - result.points[0, b]) - 1.0) < 1e-12


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31),
    vertices=st.integers(3, 40),
    h=st.integers(1, 40),
    w=st.integers(1, 40),
)
def test_grid_polygon_test_matches_a_per_pixel_crossing_count(seed, vertices, h, w):
    rng = np.random.default_rng(seed)
    angles = np.sort(rng.uniform(0, 2 * np.pi, vertices))
    radius = rng.uniform(0.1, 0.5, vertices)
    polygon = 0.5 + radius[:, None] * np.column_stack([np.cos(angles), np.sin(angles)])
    u, v = bb.GridSpec(h, w).axes()
    expected = np.zeros((h, w), bool)
    for i in range(h):
        for j in range(w):
            crossings = 0
            for a, b in zip(polygon, np.roll(polygon, -1, axis=0), strict=True):
                if (a[1] > v[i]) != (b[1] > v[i]):
                    x = a[0] + (v[i] - a[1]) * (b[0] - a[0]) / (b[1] - a[1])
                    crossings += u[j] < x
            expected[i, j] = crossings % 2 == 1
    np.testing.assert_array_equal(params.inside_polygon(u, v, polygon), expected)


def test_other_landmark_sets_use_their_convex_hull(rng):
    corners = np.array([[0.1, 0.1], [0.9, 0.1], [0.9, 0.8], [0.1, 0.8]])
    uv = np.concatenate([corners, rng.uniform(0.1, 0.8, (60, 2))])
    hull = params.outline(uv)[0]
    assert {tuple(p) for p in hull} == {tuple(p) for p in corners}
    mask = bb.fit(rng.normal(size=(64, 3)), bb.FitConfig(param="given"), uv=uv).evaluate(
        40, "mask"
    )["mask"][0]
    u, v = bb.GridSpec(40).axes()
    inside = (u[None, :] > 0.1) & (u[None, :] < 0.9) & (v[:, None] > 0.1) & (v[:, None] < 0.8)
    np.testing.assert_array_equal(mask > 0.5, inside)


@pytest.mark.parametrize("normalise", ["none", "bbox", "interocular"])
def test_prepared_points_and_bbox_uv_are_the_column_wise_steps_bitwise(normalise):
    faces = bb.synthetic_faces(5, seed=4)
    # face 0: integer coordinates whose means are exact and are landmark 5's, so centring
    # gives exact zeros (whose sign the in-place steps must keep: +0)
    rng = np.random.default_rng(4)
    ints = rng.integers(0, 1000, faces[0].shape).astype(np.float64)
    ints[5] = np.round(ints.mean(axis=0))
    ints[6] += ints[5] * len(ints) - ints.sum(axis=0)
    faces[0] = ints / 1024
    points, centroid, scale, rows, lo, hi = params.prepare_bounded(faces, normalise)
    assert (points[0, 5, :] == 0).all() and not np.signbit(points[0, 5]).any()
    mean = np.ascontiguousarray(np.moveaxis(faces, -1, 1)).mean(axis=2)  # pairwise, per row
    expected_centroid = mean * params.FLIP
    expected = faces * params.FLIP - expected_centroid[:, None]
    if normalise != "none":
        expected /= scale[:, None, None]
    assert points.tobytes() == expected.tobytes() and points.flags.c_contiguous
    assert centroid.tobytes() == expected_centroid.tobytes()
    assert rows.tobytes() == np.moveaxis(expected[..., :2], -1, 1).tobytes()
    bound_lo, bound_hi = params.bounds(points)
    assert lo.tobytes() == bound_lo.tobytes() and hi.tobytes() == bound_hi.tobytes()
    config = bb.FitConfig(normalise=normalise)
    uv = params.parameterise(points, config, box=(rows, lo, hi))
    assert uv.tobytes() == params.parameterise(points, config).tobytes()
    assert uv.shape == (5, points.shape[1], 2) and uv.flags.c_contiguous


@pytest.mark.parametrize("landmarks", [1, 3, 468])
def test_preparing_leaves_the_callers_landmarks_alone(landmarks):
    # with one landmark the (F, 3, L) transpose is already contiguous: the in-place steps must
    # still work on a copy
    faces = np.random.default_rng(landmarks).random((2, landmarks, 3))
    before = faces.copy()
    params.prepare_bounded(faces, "none")
    np.testing.assert_array_equal(faces, before)
