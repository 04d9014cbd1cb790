"""The public API: fit faces, evaluate their surfaces, measure them."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np

from . import params, surface, systems
from .backends import Backend, BackendUnavailable, get_backend
from .config import CHANNELS, FitConfig, GridSpec, parse_channels
from .params import FaceError
from .reference import ControlNets

MIN_NORMAL_Z = 0.1  # a rendered depth's uncertainty grows at most 10x where the surface is steep


@dataclass(frozen=True)
class FitResult:
    """Fitted surfaces of F faces and their metrics.

    ``points`` (F, L, 3) prepared landmarks (flipped, centred, divided by ``scale``); ``uv``
    (F, L, 2) or (L, 2); ``centroid`` (F, 3) and ``scale`` (F,) undo the preparation:
    landmarks_flipped = points * scale + centroid. ``errors`` (F, L) distance at each landmark;
    ``rmse``, ``max_error`` (F,) in prepared units; ``extent`` (F,) largest side of the face's
    x-y bounding box, so ``rmse / extent`` compares faces of any size. With a canonical base
    (``config.base``) the nets hold the displacement from the aligned canonical face
    (``nets.alignment``, metric ``alignment``: the 4x4 similarity canonical cm -> prepared
    frame, row-major); ``evaluate``, ``evaluate_points`` and the errors are of the full surface
    (``bezier_batch.surface``), and the ``depth`` channel is the displacement's z; with
    ``param="bbox"`` too (``config.rendered``), ``uv`` is the canonical UV that the surface is
    fitted over and the maps are that surface rendered over each face's x-y box
    (``nets.box``, metric ``box``; ``bezier_batch.render``): depth is then the prepared z.
    """

    ids: list[str]
    config: FitConfig
    backend: Backend
    nets: ControlNets
    points: np.ndarray
    uv: np.ndarray
    centroid: np.ndarray
    scale: np.ndarray
    errors: np.ndarray
    weights: np.ndarray | None = None

    @cached_property
    def rmse(self) -> np.ndarray:
        return np.sqrt(np.mean(self.errors**2, axis=1))

    @cached_property
    def max_error(self) -> np.ndarray:
        return self.errors.max(axis=1)

    @cached_property
    def extent(self) -> np.ndarray:
        lo, hi = params.bounds(self.points)
        return (hi - lo).max(axis=1)

    def __len__(self) -> int:
        return len(self.ids)

    def evaluate(
        self,
        grid: GridSpec | int = 256,
        channels: str | Sequence[str] = ("depth", "mask"),
        device: bool = False,
    ) -> dict:
        """Dense maps: channel -> (F, H, W) for depth, mask and uncertainty, (F, H, W, 3) for
        position and normal.

        Host NumPy views of one array (uncertainty, and position and normal of a surface with
        a base, are composed on the host: ``surface.evaluate``); with ``device=True``, one
        C-contiguous array per channel left where the backend computed them (Warp: ``wp.array``
        on its CPU or GPU; numpy: NumPy), which ``torch.from_dlpack``, ``cupy.from_dlpack``,
        ``jax.dlpack.from_dlpack`` and, on the CPU, ``numpy.from_dlpack`` take without a copy
        (``device_maps``).
        """
        grid = grid if isinstance(grid, GridSpec) else GridSpec(grid)
        channels = parse_channels(channels)
        if device:
            check_device_maps(self.backend)
            return device_maps(self.backend, self.nets, grid, channels, self.uncertainty_points)
        stacked = surface.evaluate(self.backend, self.nets, grid, channels, self.uncertainty_points)
        return split_channels(stacked, channels)

    def evaluate_points(self, uv: np.ndarray) -> np.ndarray:
        """Surface points (F, N, 3) at (N, 2) or (F, N, 2) parameters in [0, 1]^2."""
        uv = np.asarray(uv, np.float64)
        if uv.shape[-1] != 2 or not (np.isfinite(uv).all() and uv.min() >= 0 and uv.max() <= 1):
            raise ValueError("uv must be an (N, 2) or (F, N, 2) array of finite values in [0, 1]")
        return surface.evaluate_points(self.backend, self.nets, uv)

    @cached_property
    def smoothness(self) -> np.ndarray:
        """(F,) the smoothness each face was fitted with (chosen by GCV for ``auto``, by k-fold
        CV for ``cv``)."""
        if self.nets.smoothness is not None:
            return self.nets.smoothness
        return np.full(len(self), float(self.config.smoothness))

    def uncertainty_points(self, uv: np.ndarray, predictive: bool = False) -> np.ndarray:
        """(F, N) standard deviation of the depth channel at (N, 2) or (F, N, 2) uv, in its
        units: sigma(u) sqrt(phi(u)^T V phi(u)), with V = A^-1 psi^T W psi A^-1 the fit's
        sampling covariance per unit noise (A its regularised normal matrix) and sigma(u)^2 the
        local variance of the depth residuals (``bezier_batch.systems.uncertainty``).
        ``predictive``: of a new landmark there, sigma(u) sqrt(1 + phi^T V phi). Rendered
        over the x-y box (``config.rendered``), the depth at a fixed x, y moves with the
        surface along its normal n: sigma / |n_z| (|n_z| at least ``MIN_NORMAL_Z``)."""
        uv = np.asarray(uv, np.float64)
        weights = np.ones(self.uv.shape[:-1]) if self.weights is None else self.weights
        sigma = systems.uncertainty(
            self.uv, weights, self.config, self.smoothness, self._depth_residuals, uv, predictive
        )
        if self.config.rendered:
            normal_z = np.abs(surface.normal_points(self.nets, uv)[..., 2])
            sigma /= np.maximum(normal_z, MIN_NORMAL_Z)
        return sigma

    @cached_property
    def _depth_residuals(self) -> np.ndarray:
        """(F, L) depth residuals at the landmarks (the displacement's z with a base)."""
        residual = surface.evaluate_points(self.backend, self.nets, self.uv) - self.points
        if self.nets.alignment is not None:  # into the aligned frame: R^T r
            residual = np.einsum(
                "fld,fdi->fli", residual, surface.decompose(self.nets.alignment)[1]
            )
        return residual[..., 2]

    def metrics(self, face: int) -> dict:
        """JSON-ready metrics of one face, with the normalisation that its units follow."""
        return {name: values[face] for name, values in self.metric_columns().items()}

    def metric_columns(self, start: int = 0, stop: int | None = None) -> dict[str, list]:
        """``metrics`` of faces [start, stop) as columns: name -> one value per face."""
        return {name: values[start:stop] for name, values in self._metric_columns.items()}

    @cached_property
    def _metric_columns(self) -> dict[str, list]:
        """The metrics of every face, computed for all faces at once."""
        columns = {name: np.asarray(v).tolist() for name, v in self.metric_arrays.items()}
        return {**columns, "normalise": [self.config.normalise] * len(self)}

    @cached_property
    def metric_arrays(self) -> dict[str, np.ndarray]:
        """``metric_columns`` of every face as arrays (name -> (F,) or (F, 16)), without the
        ``normalise`` column (the config's, the same for every face); ``alignment`` (F, 16)
        and ``box`` (F, 4) where the fit has them."""
        columns = {
            "rmse": self.rmse,
            "max_error": self.max_error,
            "rmse_rel": self.rmse / self.extent,
            "extent": self.extent,
            "scale": self.scale,
            "min_patch_landmarks": self.nets.counts.min(axis=1),
            "max_patch_cond": self.nets.cond.max(axis=1),
        }
        if self.nets.alignment is not None:
            columns["alignment"] = self.nets.alignment.reshape(len(self), 16)
        if self.nets.box is not None:
            columns["box"] = self.nets.box
        if self.nets.smoothness is not None:
            columns["smoothness"] = self.nets.smoothness
        return columns


def split_channels(stacked: np.ndarray, channels: tuple[str, ...]) -> dict[str, np.ndarray]:
    """(F, H, W, C) stacked maps -> channel -> (F, H, W) or (F, H, W, 3) views."""
    maps, at = {}, 0
    for name in channels:
        width = CHANNELS[name]
        maps[name] = stacked[..., at] if width == 1 else stacked[..., at : at + width]
        at += width
    return maps


def device_maps(
    engine: Backend,
    nets: ControlNets,
    grid: GridSpec,
    channels: tuple[str, ...],
    uncertainty: Callable[[np.ndarray], np.ndarray] | None = None,
) -> dict:
    """Maps on ``engine``'s device: channel -> C-contiguous (F, H, W[, 3]) array. The backend
    evaluates its own channels there (and renders those of ``surface.device_rendered``); those
    that ``surface.needs_host`` (uncertainty, position and normal with a base) are composed on
    the host and copied to the device."""
    maps, wait = start_device_maps(engine, nets, grid, channels, uncertainty)
    if wait is not None:
        wait()
    return maps


def start_device_maps(
    engine: Backend,
    nets: ControlNets,
    grid: GridSpec,
    channels: tuple[str, ...],
    uncertainty: Callable[[np.ndarray], np.ndarray] | None = None,
) -> tuple[dict, Callable[[], None] | None]:
    """``device_maps`` begun: (maps, wait) with ``wait()`` blocking until they are complete,
    or None where they are already (a backend without ``start_device_maps``, channels
    composed on the host or rendered)."""
    rendered = surface.device_rendered(engine, nets, channels)
    host = tuple(c for c in channels if surface.needs_host(nets, (c,)) and c not in rendered)
    own = tuple(c for c in channels if c not in host and c not in rendered)
    maps, wait = {}, None
    if own and hasattr(engine, "start_device_maps") and not rendered and not host:
        maps, wait = engine.start_device_maps(nets, grid, own)
    elif own:
        maps = engine.device_maps(nets, grid, own)
    if rendered:
        maps.update(engine.render_maps(nets, grid, rendered))
    if host:
        stacked = surface.evaluate(engine, nets, grid, host, uncertainty)
        for name, values in split_channels(stacked, host).items():
            maps[name] = engine.device_array(values)
    return {name: maps[name] for name in channels}, wait


def check_device_maps(engine: Backend) -> None:
    """Raise BackendUnavailable unless ``engine`` can leave maps on its device."""
    if not hasattr(engine, "device_maps"):
        raise BackendUnavailable(
            f"backend {engine.name!r} cannot leave maps on the device (its arrays export no "
            "DLPack); use warp-cuda, warp-cpu or numpy for device=True and bb.stream, or "
            "evaluate() without device=True for host NumPy maps"
        )


def as_faces(landmarks: np.ndarray) -> np.ndarray:
    """(L, C) or (F, L, C) array-like -> (F, L, C) float64 (``check_face`` checks C = 3)."""
    try:
        array = np.asarray(landmarks, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"landmarks are not numeric: {exc}") from None
    if array.ndim == 2:
        array = array[None]
    if array.ndim != 3:
        raise ValueError(f"landmarks must have shape (L, 3) or (F, L, 3), got {array.shape}")
    return array


def default_ids(count: int) -> list[str]:
    return [str(i) for i in range(count)]


def fit(
    landmarks: np.ndarray,
    config: FitConfig | None = None,
    *,
    backend: str | Backend = "numpy",
    ids: Sequence[str] | None = None,
    uv: np.ndarray | None = None,
    weights: np.ndarray | None = None,
) -> FitResult:
    """Fit piecewise Bezier surfaces to faces.

    landmarks: (L, 3) or (F, L, 3) MediaPipe normalised coordinates. uv: (L, 2) or (F, L, 2)
    for ``param='given'``. weights: (L,) or (F, L), 0 leaves a landmark out of the fit (it still
    counts in the errors). Raises FaceError naming the first bad face.
    """
    config = config or FitConfig()
    faces = as_faces(landmarks)
    ids = list(ids) if ids is not None else default_ids(len(faces))
    if len(ids) != len(faces):
        raise ValueError(f"{len(ids)} ids for {len(faces)} faces")
    for face_id, face in zip(ids, faces, strict=True):
        params.check_face(face, face_id, config.param)
    return fit_checked(faces, ids, config, get_backend(backend), uv, weights)


def fit_checked(
    faces: np.ndarray,
    ids: list[str],
    config: FitConfig,
    engine: Backend,
    uv: np.ndarray | None = None,
    weights: np.ndarray | None = None,
) -> FitResult:
    """``fit`` of (F, L, 3) float64 faces that have passed ``params.check_face`` (the
    dispatcher checks each face as it reads it)."""
    points, centroid, scale, rows, lo, hi = params.prepare_bounded(faces, config.normalise)
    uv = params.parameterise(points, config, uv, (rows, lo, hi))
    if weights is not None:
        weights = np.asarray(weights, np.float64)[..., : points.shape[1]]
    targets, alignment = surface.align(points, config, weights)
    nets = fit_nets(engine, uv, targets, config, weights)
    nets = replace(nets, outline=params.outline(uv), alignment=alignment)
    if config.rendered:  # maps over the x-y box: its outline there, and the box
        box_uv = params.parameterise(points, replace(config, base="none"), None, (rows, lo, hi))
        nets = replace(nets, outline=params.outline(box_uv), box=np.concatenate([lo, hi], 1))
    squared = surface.landmark_residuals(engine, nets, uv, points, targets)
    squared *= squared  # then summed per landmark: 3x faster than einsum or sum(axis=-1)
    errors = squared[..., 0] + squared[..., 1]
    errors += squared[..., 2]
    np.sqrt(errors, out=errors)
    result = FitResult(ids, config, engine, nets, points, uv, centroid, scale, errors, weights)
    result.__dict__["extent"] = (hi - lo).max(axis=1)  # the cached property: bounds known here
    return result


def fit_nets(
    engine: Backend,
    uv: np.ndarray,
    points: np.ndarray,
    config: FitConfig,
    weights: np.ndarray | None,
) -> ControlNets:
    """``engine.fit``; with ``smoothness="auto"`` (or ``"cv"``), each face's smoothness is
    chosen by GCV (or k-fold CV: ``systems.choose_smoothness``, on the host) and the engine
    fits the faces of each chosen value together; ``nets.smoothness`` records the choice."""
    if not isinstance(config.smoothness, str):
        return engine.fit(uv, points, config, weights)
    chosen = systems.choose_smoothness(uv, points, config, weights)
    parts, order = [], []
    for value in np.unique(chosen):
        faces = np.flatnonzero(chosen == value)
        part_uv = uv if uv.ndim == 2 else uv[faces]
        part_w = weights if weights is None or weights.ndim == 1 else weights[faces]
        parts.append(engine.fit(part_uv, points[faces], replace(config, smoothness=value), part_w))
        order.append(faces)
    inverse = np.argsort(np.concatenate(order))
    nets, counts, cond = (
        np.concatenate([getattr(part, name) for part in parts])[inverse]
        for name in ("nets", "counts", "cond")
    )
    return ControlNets(config, nets, counts, cond, smoothness=chosen)


def holdout_rmse(
    landmarks: np.ndarray,
    config: FitConfig | None = None,
    *,
    folds: int = 5,
    seed: int = 0,
    backend: str | Backend = "numpy",
    uv: np.ndarray | None = None,
) -> np.ndarray:
    """k-fold held-out RMSE (F,): each landmark's error when its fold was left out of the fit.

    Landmarks are assigned to folds by one seeded permutation shared by all faces.
    """
    if folds < 2:
        raise ValueError(f"folds must be >= 2, got {folds}")
    faces = as_faces(landmarks)
    count = min(faces.shape[1], params.MESH_LANDMARKS) if uv is None else faces.shape[1]
    fold_of = np.random.default_rng(seed).permutation(count) % folds
    squared = np.zeros((faces.shape[0], count))
    for k in range(folds):
        held = fold_of == k
        result = fit(faces, config, backend=backend, uv=uv, weights=(~held).astype(np.float64))
        squared[:, held] = result.errors[:, held] ** 2
    return np.sqrt(squared.mean(axis=1))


__all__ = ["FaceError", "FitResult", "fit", "holdout_rmse", "split_channels"]
