"""Beyond the paper: the canonical base and its alignment (bezier_batch.surface), the coupled
fit, automatic smoothing, uncertainty; each new mode on every backend against the reference."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import bezier_batch as bb
from bezier_batch import params, surface, systems
from bezier_batch.synth import _rotations

CANONICAL = bb.FitConfig(param="canonical")


def similarity(angles, scale: float, shift) -> np.ndarray:
    """(4, 4) similarity: scale * rotation(angles), then shift."""
    out = np.eye(4)
    out[:3, :3] = scale * _rotations(np.asarray(angles, float)[None])[0]
    out[:3, 3] = shift
    return out


def test_canonical_face_has_zero_displacement():
    result = bb.fit(bb.sample_faces()["canonical"], CANONICAL)
    assert result.config.base == "canonical"
    assert np.abs(result.nets.nets).max() < 1e-12
    assert result.rmse[0] < 1e-12 * result.extent[0]
    maps = result.evaluate(32, "depth")
    assert np.abs(maps["depth"]).max() < 1e-12


@settings(max_examples=15, deadline=None)
@given(
    angles=st.tuples(*[st.floats(-0.4, 0.4)] * 3),
    scale=st.floats(0.02, 0.2),
    shift=st.tuples(*[st.floats(-0.1, 0.1)] * 3),
)
def test_similarity_of_the_canonical_face_is_recovered(angles, scale, shift):
    """Points = M C (in the prepared frame): the alignment is M and the displacement is 0."""
    transform = similarity(angles, scale, shift)
    xyz = params.canonical_face().xyz
    points = (xyz @ transform[:3, :3].T + transform[:3, 3])[None]
    found = surface.umeyama(xyz, points)
    np.testing.assert_allclose(found[0], transform, atol=1e-12)
    targets = surface.displacement_targets(points, found)
    assert np.abs(targets).max() < 1e-12 * scale * 20


def test_similarity_transformed_face_through_fit():
    """Landmarks in image coordinates that are a similarity of the canonical face: fit recovers
    the transform (up to the preparation's flip and centring) and a zero displacement."""
    transform = similarity((0.1, -0.2, 0.15), 0.03, (0.0, 0.0, 0.0))
    xyz = params.canonical_face().xyz
    prepared = xyz @ transform[:3, :3].T
    landmarks = prepared * np.array([1.0, -1.0, -1.0]) + np.array([0.5, 0.5, 0.0])
    result = bb.fit(landmarks, CANONICAL)
    expected = transform.copy()
    expected[:3, 3] = -(xyz.mean(axis=0) @ transform[:3, :3].T)  # centred on the centroid
    np.testing.assert_allclose(result.nets.alignment[0], expected, atol=1e-12)
    assert np.abs(result.nets.nets).max() < 1e-12
    assert result.rmse[0] < 1e-12
    np.testing.assert_allclose(result.metrics(0)["alignment"], expected.ravel(), atol=1e-12)


def test_alignment_ignores_held_out_landmarks(real_face):
    """Weight 0 landmarks never inform the alignment: moving them changes nothing."""
    weights = np.ones(468)
    weights[100:200] = 0.0
    moved = real_face.copy()
    moved[100:200] += 0.05
    a = bb.fit(real_face, CANONICAL, weights=weights)
    b = bb.fit(moved, CANONICAL, weights=weights)
    # the centroid moves with the landmarks; the alignment is the same in image coordinates
    shift = b.centroid - a.centroid
    np.testing.assert_allclose(a.nets.alignment[0, :3, :3], b.nets.alignment[0, :3, :3])
    np.testing.assert_allclose(
        a.nets.alignment[0, :3, 3] - shift[0], b.nets.alignment[0, :3, 3], atol=1e-12
    )
    np.testing.assert_allclose(a.nets.nets, b.nets.nets, atol=1e-12)


def test_base_interpolates_the_mesh_and_is_continuous():
    face = params.canonical_face()
    np.testing.assert_allclose(surface.base_points(face.uv), face.xyz, atol=1e-9)
    # a fine line across the whole domain, through the mesh and out past the oval: no jumps
    t = np.linspace(0.0, 1.0, 20001)
    line = np.stack([t, 0.3 + 0.4 * t], axis=-1)
    steps = np.linalg.norm(np.diff(surface.base_points(line), axis=0), axis=-1)
    assert steps.max() < 200 * np.median(steps[steps > 0]) and steps.max() < 0.05


def test_base_is_c1_across_the_mesh_edges():
    """The base's gradient is continuous across every interior edge of the UV mesh (a
    piecewise-linear base jumps there by a fair share of the gradient itself): stepping 1e-8
    to either side of each edge's midpoint changes it by less than 1e-4 of its size."""
    face = params.canonical_face()
    tri = face.triangles
    edges = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    unique, count = np.unique(edges, axis=0, return_counts=True)
    inner = unique[count == 2]  # shared by two triangles
    a, b = face.uv[inner[:, 0]], face.uv[inner[:, 1]]
    middle = (a + b) / 2
    across = (b - a)[:, ::-1] * np.array([1.0, -1.0])
    across /= np.linalg.norm(across, axis=1, keepdims=True)
    side = [np.stack(surface.base_derivatives(middle + e * 1e-8 * across), -1) for e in (1, -1)]
    jump = np.linalg.norm(side[0] - side[1], axis=(-1, -2))
    assert np.all(jump < 1e-4 * np.linalg.norm(side[0], axis=(-1, -2)))
    # the gradient is that of base_points: central differences agree (at triangle centroids)
    centroids = face.uv[tri].mean(axis=1)
    du, dv = surface.base_derivatives(centroids)
    for step, want in ((np.array([1e-6, 0.0]), du), (np.array([0.0, 1e-6]), dv)):
        ahead, behind = surface.base_points(centroids + step), surface.base_points(centroids - step)
        numeric = (ahead - behind) / 2e-6
        np.testing.assert_allclose(want, numeric, atol=1e-4 * np.abs(want).max())


def test_full_surface_has_no_gradient_seams(real_face):
    """base + displacement along three lines inside the face, across many mesh triangles: the
    largest second difference falls as h^2 (about 1/16 when h falls 4x), as a C1 surface's
    does; a gradient seam (the piecewise-linear base's, at every edge) makes it fall as h
    (about 1/4: measured 0.18-0.27 with that base)."""
    result = bb.fit(real_face, CANONICAL)
    for u0, v0, u1, v1 in (
        (0.25, 0.45, 0.75, 0.45),
        (0.35, 0.25, 0.35, 0.75),
        (0.3, 0.35, 0.7, 0.65),
    ):
        largest = []
        for count in (2001, 8001):
            t = np.linspace(0.0, 1.0, count)[:, None]
            points = result.evaluate_points(np.array([u0, v0]) + t * np.array([u1 - u0, v1 - v0]))
            largest.append(np.linalg.norm(np.diff(points[0], 2, axis=0), axis=-1).max())
        assert largest[1] / largest[0] < 0.1


def test_full_surface_channels_are_the_composition(real_face):
    """position = R (s B + D) + t and depth = D_z, reproduced from nets + alignment alone."""
    result = bb.fit(real_face, CANONICAL)
    grid = bb.GridSpec(24, 20)
    maps = result.evaluate(grid, "depth,position,normal,mask")
    uv = surface.grid_points(grid).reshape(-1, 2)
    displacement = bb.reference.evaluate_points(result.nets, uv)
    expected = surface.compose(result.nets.alignment, surface.base_points(uv), displacement)
    np.testing.assert_allclose(maps["position"].reshape(1, -1, 3), expected, atol=1e-12)
    np.testing.assert_allclose(maps["depth"].reshape(1, -1), displacement[..., 2], atol=1e-12)
    np.testing.assert_allclose(result.evaluate_points(uv), expected, atol=1e-12)
    # normals: unit, pointing out of the face
    normal = maps["normal"][0]
    np.testing.assert_allclose(np.linalg.norm(normal, axis=-1), 1.0, atol=1e-12)
    assert np.median(normal[maps["mask"][0] > 0, 2]) > 0.5  # the face looks at the viewer


def assert_close_maps(got: dict, want: dict, tolerance: float) -> None:
    for name, array in want.items():
        scale = max(np.abs(array).max(), 1e-12)
        assert np.abs(got[name] - array).max() <= tolerance * scale, name


def faces_like(real_face, rng, count: int = 3) -> np.ndarray:
    """``count`` faces: the astronaut, jittered by 1e-3 (image units)."""
    return real_face + rng.normal(0.0, 1e-3, (count, *real_face.shape))


def test_base_mode_matches_the_reference(backend, real_face, rng):
    faces = faces_like(real_face, rng)
    weights = (rng.random((3, 468)) > 0.2).astype(float)
    want = bb.fit(faces, CANONICAL, weights=weights)
    got = bb.fit(faces, CANONICAL, weights=weights, backend=backend)
    np.testing.assert_allclose(got.nets.alignment, want.nets.alignment)
    np.testing.assert_allclose(got.errors, want.errors, atol=2e-5 * want.extent.max())
    channels = "depth,position,normal,mask"
    assert_close_maps(got.evaluate(40, channels), want.evaluate(40, channels), 2e-4)


def test_paper_mode_is_the_paper():
    config = bb.FitConfig.paper(param="canonical")
    assert (config.base, config.fit, config.smoothness, config.blend) == (
        "none",
        "patch",
        0.0,
        "gaussian",
    )
    with pytest.raises(bb.ConfigError, match="base='canonical' needs param='canonical' or"):
        bb.FitConfig(param="given", base="canonical")
    with pytest.raises(bb.ConfigError, match="smoothness"):
        bb.FitConfig(smoothness="often")


def test_one_system_per_face_is_the_reference_fit_when_not_coupled(real_face):
    """systems' block-diagonal system of fit='patch' is exactly the reference's patches."""
    for param in ("bbox", "canonical"):
        config = bb.FitConfig(param=param, base="none", fit="patch", smoothness=1e-4)
        points, _, _ = params.prepare(real_face[None], "none")
        uv = params.parameterise(points, config)
        want = bb.reference.fit(uv, points, config)
        got = systems.fit(uv, points, config)
        np.testing.assert_allclose(got.nets, want.nets, atol=1e-12)


def polynomial_case(rng, count: int, degree: tuple[int, int]):
    """(uv (count, 2), points (count, 3), f) with f a random polynomial of degree (p, q)."""
    p, q = degree
    coefficients = rng.normal(size=(p + 1, q + 1, 3))

    def f(uv):
        powers_u = uv[..., 0, None] ** np.arange(p + 1)
        powers_v = uv[..., 1, None] ** np.arange(q + 1)
        return np.einsum("...i,...j,ijd->...d", powers_u, powers_v, coefficients)

    uv = rng.random((count, 2))
    return uv, f(uv), f


def test_coupled_fit_reproduces_polynomials_across_patch_boundaries(backend, rng):
    """150 landmarks for 5x5 bicubic patches: most windows hold fewer landmarks than control
    points, so patches fitted alone cannot find the polynomial; the coupled fit, whose penalty
    vanishes on a polynomial, reproduces it everywhere, across every patch boundary (up to the
    ridge's pull, hence a tiny ridge)."""
    uv, points, f = polynomial_case(rng, 150, (3, 3))
    config = bb.FitConfig(patches=5, smoothness=0.0, ridge=1e-13, param="given", fit="coupled")
    nets = backend.fit(uv, points[None], config)
    t = np.linspace(0.0, 1.0, 41)
    query = np.stack(np.meshgrid(t, t), axis=-1).reshape(-1, 2)  # 0.2-spaced patch borders
    want = f(query)
    scale = np.abs(want).max()
    got = backend.evaluate_points(nets, query)[0]
    assert np.abs(got - want).max() < 1e-4 * scale
    alone = bb.reference.fit(uv, points[None], bb.FitConfig(**{**config.__dict__, "fit": "patch"}))
    assert np.abs(bb.reference.evaluate_points(alone, query)[0] - want).max() > 1e-2 * scale


@pytest.mark.parametrize("smoothing", ["auto", "cv"], ids=["gcv", "cv"])
def test_gcv_and_cv_smooth_noisier_faces_more(smoothing):
    clean = bb.synthetic_faces(6, seed=5, noise=1e-4)
    noisy = clean + np.random.default_rng(1).normal(0.0, 4e-3, clean.shape)
    for config in (
        bb.FitConfig(param="canonical", fit="patch", smoothness=smoothing),
        bb.FitConfig(
            param="canonical", fit="coupled", patches=4, penalty="differences", smoothness=smoothing
        ),
        bb.FitConfig(param="canonical", smoothness=smoothing),  # coupled, bending, 8 x 8
    ):
        low = bb.fit(clean, config).smoothness
        high = bb.fit(noisy, config).smoothness
        assert set(low) | set(high) <= set(systems.lambdas(config))
        assert np.all(high >= low) and np.mean(np.log(high)) > np.mean(np.log(low)) + 1.0


def test_chosen_smoothness_is_recorded_and_reproduces_the_fit(real_face):
    config = bb.FitConfig(param="canonical", smoothness="auto", fit="coupled")
    result = bb.fit(real_face, config)
    chosen = result.smoothness[0]
    assert result.metrics(0)["smoothness"] == chosen
    fixed = bb.fit(real_face, bb.FitConfig(param="canonical", smoothness=chosen, fit="coupled"))
    np.testing.assert_allclose(result.nets.nets, fixed.nets.nets, atol=1e-12)


@pytest.mark.parametrize("patches", [(1, 1), (3, 5), (10, 10)])
def test_uncertainty_quadratic_skips_only_zeros(patches, rng):
    """``_quadratic`` sums phi^T M phi over each point's covering patches alone: the dense
    product's values, for shared and per-face points (window borders and corners included)."""
    config = bb.FitConfig(param="canonical", patches=patches)
    size = config.layout.count * config.coefficients
    matrix = rng.normal(size=(2, size, size))
    edges = np.array([[0.0, 0.0], [1.0, 1.0], [0.5, 0.25], [0.3125, 0.6875]])
    query = np.concatenate([rng.random((2, 300, 2)), np.broadcast_to(edges, (2, 4, 2))], axis=1)
    for m, q in ((matrix[:1], query[0]), (matrix, query), (matrix[:1], query)):
        phi = systems.designs(q, config)[0]
        want = np.einsum("...nc,...nc->...n", phi @ m, phi)
        np.testing.assert_allclose(systems._quadratic(m, q, config), want, rtol=1e-10, atol=1e-12)


def test_uncertainty_grows_in_a_hole(real_face):
    """The 82 landmarks within 0.1 (uv) of the face's centre left out: the surface's standard
    deviation there doubles (4 x 4; 1.98x for the default's finer 8 x 8 bending fit), and
    exceeds the rest of the face's."""
    uv = params.canonical_face().uv
    hole = np.linalg.norm(uv - np.array([0.5, 0.5]), axis=1) < 0.1
    for config, growth in (
        (bb.FitConfig(param="canonical", fit="patch"), 2.0),
        (bb.FitConfig(param="canonical", patches=4, penalty="differences"), 2.0),
        (bb.FitConfig(param="canonical"), 1.9),
    ):
        full = bb.fit(real_face, config).uncertainty_points(uv)[0]
        holed = bb.fit(real_face, config, weights=(~hole).astype(float)).uncertainty_points(uv)[0]
        assert np.median(holed[hole]) > growth * np.median(full[hole])
        assert np.median(holed[hole]) > 1.4 * np.median(holed[~hole])
        assert np.all(holed > 0)


@pytest.mark.parametrize("fit", ["coupled", "patch"])
def test_uncertainty_is_the_fits_sampling_spread(fit, monkeypatch, rng):
    """With unit landmark noise, the surface's sigma(u) is the standard deviation of the fitted
    surface over noise draws: |phi(u)^T M|, M the fit's linear map from the training landmarks
    (the sandwich A^-1 psi^T W psi A^-1; for ``patch`` with the full psi^T W psi, as
    neighbouring patches share landmarks), not the Bayesian posterior phi^T A^-1 phi."""
    monkeypatch.setattr(
        systems, "_local_variance", lambda uv, w, sq, overall, q: np.ones(q.shape[:-1])[None]
    )
    config = bb.FitConfig(param="canonical", fit=fit, patches=(3, 4), smoothness=1e-4)
    uv = params.canonical_face().uv
    weights = (rng.random(468) > 0.2).astype(float)
    query = rng.random((50, 2)) * 0.8 + 0.1
    operator = systems.shared_operator(uv, weights, config)[0].reshape(-1, 468)
    spread = np.linalg.norm(systems.designs(query, config)[0] @ operator * weights, axis=-1)
    residuals = rng.normal(size=(1, 468))
    got = systems.uncertainty(uv, weights, config, np.array([1e-4]), residuals, query)
    np.testing.assert_allclose(got[0], spread, rtol=1e-8)
    new = systems.uncertainty(uv, weights, config, np.array([1e-4]), residuals, query, True)
    np.testing.assert_allclose(new[0], np.sqrt(1 + spread**2), rtol=1e-8)


def test_uncertainty_map_is_the_points_on_the_grid(real_face):
    result = bb.fit(real_face, bb.FitConfig(param="canonical", smoothness="auto"))
    grid = bb.GridSpec(12, 10)
    maps = result.evaluate(grid, "uncertainty,depth")
    expected = result.uncertainty_points(surface.grid_points(grid).reshape(-1, 2))
    np.testing.assert_allclose(maps["uncertainty"].reshape(1, -1), expected)
    with pytest.raises(ValueError, match="uncertainty"):
        bb.reference.evaluate(result.nets, grid, ("uncertainty",))


@pytest.mark.parametrize(
    "config",
    [
        bb.FitConfig(param="canonical", fit="coupled", smoothness="auto"),
        bb.FitConfig(fit="coupled", smoothness="auto"),
        bb.FitConfig(smoothness="auto", patches=(3, 5), degree=(2, 4)),
    ],
    ids=["canonical-coupled-auto", "bbox-coupled-auto", "bbox-patch-auto"],
)
def test_new_modes_match_the_reference(backend, real_face, rng, config):
    faces = faces_like(real_face, rng, 2)
    weights = (rng.random((2, 468)) > 0.1).astype(float)
    want = bb.fit(faces, config, weights=weights)
    got = bb.fit(faces, config, weights=weights, backend=backend)
    np.testing.assert_array_equal(got.smoothness, want.smoothness)
    np.testing.assert_allclose(got.errors, want.errors, atol=2e-5 * want.extent.max())
    channels = "depth,position,normal,mask,uncertainty"
    assert_close_maps(got.evaluate(24, channels), want.evaluate(24, channels), 2e-4)


def test_shared_coupled_fit_runs_on_the_device_and_matches(backend, real_face, rng):
    """A shared parameterisation's coupled fit is one linear map (``systems.shared_operator``)
    that Warp and OpenCL apply on the device, as they do the per-patch one."""
    faces = faces_like(real_face, rng, 3)
    config = bb.FitConfig(param="canonical", fit="coupled", patches=(3, 5))
    want = bb.fit(faces, config)
    got = bb.fit(faces, config, backend=backend)
    scale = np.abs(want.nets.nets).max()
    assert np.abs(got.nets.nets - want.nets.nets).max() < 1e-5 * scale
    np.testing.assert_allclose(got.nets.cond, want.nets.cond, rtol=1e-9)


@pytest.mark.parametrize("smoothing", ["auto", "cv"], ids=["gcv", "cv"])
def test_screened_in_float32_chooses_as_float64(monkeypatch, real_face, smoothing):
    """GCV's and cv's float32 screening (8 x 8 bending) picks float64's smoothness, also for a
    face made a near-tie (bisected between two faces that choose differently), which it
    rescores."""
    config = bb.FitConfig(param="canonical", patches=8, smoothness=smoothing)
    faces = np.concatenate([bb.synthetic_faces(6, seed=9, noise=n) for n in (1e-4, 5e-3)])
    points = params.prepare(np.concatenate([faces, real_face[None]]), "none")[0]
    uv = params.parameterise(points, config)
    weights = np.ones(points.shape[1])
    targets = surface.align(points, config, weights)[0]
    values = systems.lambdas(config)
    if smoothing == "cv":
        name, maps = "_cv_scores", [systems.cv_map(uv, weights, config, v) for v in values]
    else:
        name, maps = (
            "_residual_scores",
            [systems.shared_system(uv, weights, config, v) for v in values],
        )
    exact = getattr(systems, name)  # float64: the reference choice

    def choice(part):
        return np.argmin(exact(maps, part, weights, np.float64), axis=0)

    first = choice(targets)
    a, b = targets[0], targets[int(np.flatnonzero(first != first[0])[0])]
    lo, hi = 0.0, 1.0
    for _ in range(40):  # the mixture where the choice changes
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if choice(((1 - mid) * a + mid * b)[None])[0] == first[0] else (lo, mid)
    tie = ((1 - lo) * a + lo * b)[None]
    best = np.sort(exact(maps, tie, weights, np.float64)[:, 0])
    assert best[1] - best[0] < systems.SCREEN_MARGIN * best[0]
    batch = np.concatenate([targets, tie])
    rescored = []

    def spy(maps, part, weights, dtype):
        rescored.extend([len(part)] if dtype == np.float64 else [])
        return exact(maps, part, weights, dtype)

    monkeypatch.setattr(systems, name, spy)
    chosen = systems.choose_smoothness(uv, batch, config, weights)
    np.testing.assert_array_equal(chosen, np.asarray(values)[choice(batch)])
    assert rescored and sum(rescored) < len(batch)  # the near-tie, not every face


@pytest.mark.parametrize(
    "fit, layout",
    [
        ("coupled", {"patches": (3, 4), "penalty": "differences"}),  # RSS by the projection
        ("coupled", {}),  # the default, 8 x 8 bending: K C > L, RSS by the hat matrix
        ("patch", {"patches": (3, 4)}),
    ],
    ids=["coupled", "coupled-8x8", "patch"],
)
@pytest.mark.parametrize("held_out", [False, True], ids=["all", "held-out"])
@pytest.mark.parametrize("smoothing", ["auto", "cv"], ids=["gcv", "cv"])
def test_shared_gcv_is_the_per_face_gcv(fit, layout, held_out, smoothing, rng):
    """Shared uv and weights (one cached operator, or CV map, per smoothness for all faces)
    choose the smoothness of one system per face, and fit the same nets (float64)."""
    faces = np.concatenate(
        [bb.synthetic_faces(4, seed=int(rng.integers(1 << 30)), noise=n) for n in (1e-4, 5e-3)]
    )
    config = bb.FitConfig(param="canonical", fit=fit, smoothness=smoothing, **layout)
    weights = (rng.random(468) > 0.2).astype(float) if held_out else np.ones(468)
    points = params.prepare(faces, "none")[0]
    uv = params.parameterise(points, config)
    targets = surface.align(points, config, weights)[0]
    each_uv = np.broadcast_to(uv, points.shape[:2] + (2,))
    each_w = np.broadcast_to(weights, points.shape[:2])
    shared = systems.choose_smoothness(uv, targets, config, weights)
    each = systems.choose_smoothness(each_uv, targets, config, each_w)  # one system per face
    np.testing.assert_array_equal(shared, each)
    assert len(set(shared)) > 1
    got = systems.fit(uv, targets, config, weights, smoothness=shared)
    want = systems.fit(each_uv, targets, config, each_w, smoothness=shared)
    np.testing.assert_allclose(got.nets, want.nets, rtol=0, atol=1e-9 * np.abs(want.nets).max())
    np.testing.assert_allclose(got.cond, want.cond, rtol=1e-9)
    np.testing.assert_array_equal(got.counts, want.counts)


def test_shared_weights_alignment_and_errors_are_the_per_face_ones(rng):
    """umeyama with (L,) weights is that with (F, L) weights; fit errors measured in the
    aligned frame are those of the composed surface."""
    faces = bb.synthetic_faces(3, seed=int(rng.integers(1 << 30)))
    weights = (rng.random(468) > 0.2).astype(float)
    xyz = surface.canonical_points(468)
    points = params.prepare(faces, "none")[0]
    shared = surface.umeyama(xyz, points, weights)
    each = surface.umeyama(xyz, points, np.broadcast_to(weights, points.shape[:2]))
    np.testing.assert_allclose(shared, each, rtol=0, atol=1e-12)
    result = bb.fit(faces, CANONICAL, weights=weights)
    composed = np.linalg.norm(result.evaluate_points(result.uv) - result.points, axis=-1)
    np.testing.assert_allclose(result.errors, composed, rtol=0, atol=1e-12)


def test_bending_penalty_is_the_thin_plate_energy_in_closed_form(rng):
    """A quadratic f = a u^2 + b u v + c v^2 in one patch's Bernstein basis: P^T M P is its
    bending energy (4 a^2 + 2 b^2 + 4 c^2) times the window's area inside [0, 1]^2; for a
    window past the border only the inside counts, and the penalty vanishes on planes."""
    a, b, c = rng.normal(size=3)
    for window in (np.array([0.2, 0.5, 0.1, 0.6]), np.array([-0.25, 0.5, 0.75, 1.3])):
        s, t = np.meshgrid(np.linspace(0, 1, 7), np.linspace(0, 1, 7), indexing="ij")
        u = window[0] + s.ravel() * (window[1] - window[0])
        v = window[2] + t.ravel() * (window[3] - window[2])
        basis = bb.reference.tensor_basis(s.ravel(), t.ravel(), 3, 3)  # (49, 16)
        for f, energy in (
            (a * u * u + b * u * v + c * v * v, 4 * a * a + 2 * b * b + 4 * c * c),
            (a * u + b * v + c, 0.0),
        ):
            net = np.linalg.lstsq(basis, f, rcond=None)[0]
            inside = (min(window[1], 1) - max(window[0], 0)) * (
                min(window[3], 1) - max(window[2], 0)
            )
            got = net @ systems.bending_matrix(window, (3, 3)) @ net
            assert got == pytest.approx(energy * inside, rel=1e-9, abs=1e-9)
    with pytest.raises(bb.ConfigError, match="bending"):
        bb.FitConfig(penalty="bending", fit="patch")


def test_bending_penalty_fits_through_every_backend(backend, real_face, rng):
    """penalty='bending' (coupled, auto: its own smoothness grid) matches the reference."""
    faces = faces_like(real_face, rng, 2)
    config = bb.FitConfig(param="canonical", patches=5, penalty="bending")
    want = bb.fit(faces, config)
    assert set(want.smoothness) <= set(systems.BENDING_LAMBDAS)
    got = bb.fit(faces, config, backend=backend)
    np.testing.assert_array_equal(got.smoothness, want.smoothness)
    np.testing.assert_allclose(got.errors, want.errors, atol=2e-5 * want.extent.max())
    assert bb.FitConfig.from_dict(config.to_dict()) == config
