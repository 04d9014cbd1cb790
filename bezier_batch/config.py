"""Configuration: frozen dataclasses, validated once when built.

``FitConfig`` holds every choice of the method; ``PatchLayout`` is the partition of [0, 1]^2 that
it implies; ``GridSpec`` is a dense evaluation grid. Kernels and the reference assume these
contracts and do not re-check them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

Blend = Literal["smooth", "gaussian"]
Param = Literal["bbox", "canonical", "given"]
Normalise = Literal["none", "bbox", "interocular"]
Base = Literal["canonical", "none"]
Fit = Literal["patch", "coupled"]
Penalty = Literal["differences", "bending"]

BLENDS = ("smooth", "gaussian")
PARAMS = ("bbox", "canonical", "given")
NORMALISES = ("none", "bbox", "interocular")
BASES = ("canonical", "none")
FITS = ("patch", "coupled")
PENALTIES = ("differences", "bending")
SMOOTHINGS = ("auto", "cv")  # smoothness chosen per face: GCV, k-fold cross-validation
MAX_DEGREE = 8

#: channel name -> number of components, in the order maps are stacked.
CHANNELS: dict[str, int] = {"depth": 1, "position": 3, "normal": 3, "mask": 1, "uncertainty": 1}
#: channels computed on the host from the fit (``bezier_batch.surface.evaluate``), not by
#: backends: ``uncertainty``, the depth channel's standard deviation.
HOST_CHANNELS = ("uncertainty",)


class ConfigError(ValueError):
    """A configuration value is out of range; the message says which and how to fix it."""


def _pair(value: int | tuple[int, int], name: str) -> tuple[int, int]:
    pair = (value, value) if isinstance(value, (int, np.integer)) else tuple(value)
    if len(pair) != 2 or not all(isinstance(v, (int, np.integer)) for v in pair):
        raise ConfigError(f"{name} must be an int or a pair of ints, got {value!r}")
    return int(pair[0]), int(pair[1])


@dataclass(frozen=True)
class PatchLayout:
    """R x C overlapping patches over [0, 1]^2.

    Patch k = r * cols + c covers cell [c/C, (c+1)/C] x [r/R, (r+1)/R] in (u, v), widened by
    ``overlap`` times the cell's size on each side; windows are not clipped to [0, 1], so the
    blend weights stay positive up to the domain's border.
    """

    rows: int = 4
    cols: int = 4
    overlap: float = 0.25

    def __post_init__(self) -> None:
        if not (1 <= self.rows <= 64 and 1 <= self.cols <= 64):
            raise ConfigError(f"patches must be 1..64 per direction, got {self.rows}x{self.cols}")
        if not (0.0 < self.overlap <= 1.0):
            raise ConfigError(
                f"overlap must be in (0, 1] (a fraction of a cell on each side), got {self.overlap}"
            )

    @property
    def count(self) -> int:
        """K, the number of patches."""
        return self.rows * self.cols

    def windows(self) -> np.ndarray:
        """(K, 4) float64 windows ``u0, u1, v0, v1``, patch k = r * cols + c."""
        r, c = np.divmod(np.arange(self.count), self.cols)
        du, dv = 1.0 / self.cols, 1.0 / self.rows
        return np.stack(
            [
                (c - self.overlap) * du,
                (c + 1 + self.overlap) * du,
                (r - self.overlap) * dv,
                (r + 1 + self.overlap) * dv,
            ],
            axis=1,
        )


@dataclass(frozen=True)
class FitConfig:
    """Every choice of the method (defaults: overlap 0.25, bicubic, smooth blend; ``patches``,
    ``base``, ``fit``, ``smoothness`` and ``penalty`` default by ``param``, resolved when built).

    - ``patches``: (rows, cols) of the patch layout. Default: 10x10 for the coupled fit of a
      canonical base (``param="canonical"``'s default, and the rendered bbox maps'; with the
      bending penalty and ``smoothness="cv"`` the most accurate there on real faces,
      bench/results/cpu-accuracy-v8-real*), 4x4 otherwise.

    - ``degree``: (p, q), the Bezier degree in u and in v, 1..8 each.
    - ``blend``: ``smooth`` (weight (16 s(1-s) t(1-t))^2, zero with its first derivative at the
      window border: a C1 surface) or ``gaussian`` (the paper: exp(-|st - 1/2|^2 / 2 sigma^2),
      cut off at the window border, which leaves a seam).
    - ``sigma``: the Gaussian's width in patch-local units (the window is [0, 1]).
    - ``ridge``, ``smoothness``: regularisers of each patch's least squares, both multiplied by
      the expected number of landmarks in a window (L times the window's area), so one value
      works for any landmark density. ``ridge`` pulls control points toward the face's centroid,
      ``smoothness`` penalises second differences of the control net along u and along v;
      ``"auto"`` picks it per face by generalised cross-validation, ``"cv"`` by 5-fold
      cross-validation over the landmarks (the same cost with a shared uv; more accurate on
      real faces, whose landmark errors are not independent: ``bench/smoothing_probe.py``),
      both over ``bezier_batch.systems.lambdas``.
      Default: ``cv`` for ``param="canonical"`` or a canonical base, 1e-4 otherwise.
    - ``param``: ``bbox`` (the paper), ``canonical`` (MediaPipe's canonical UVs) or ``given``.
    - ``normalise``: scale normalisation after centring: ``none``, ``bbox`` (largest side of the
      x-y bounding box becomes 1) or ``interocular`` (outer eye corners 33 and 263 at distance 1).
    - ``base``: ``canonical`` fits the displacement from MediaPipe's canonical face, similarity-
      aligned to each face, over the canonical UV (``bezier_batch.surface``; the default of
      ``param="canonical"``); with ``param="bbox"`` that surface is rendered over the face's x-y
      box (``bezier_batch.render``), so the maps are image-aligned like the paper's. ``none``:
      the landmarks themselves over ``param``'s uv (the default of the other
      parameterisations).
    - ``fit``: ``patch`` (each patch fitted alone, the paper) or ``coupled`` (all patches of a
      face in one least-squares system of the blended surface, with a penalty that makes
      neighbouring patches agree where their windows overlap; ``bezier_batch.systems``).
      Default: ``coupled`` for ``param="canonical"`` or a canonical base (one shared linear
      map, applied on the device), ``patch`` otherwise (a per-face coupled system is solved on
      the host).
    - ``penalty``: what ``smoothness`` weighs: ``differences`` (second differences of each
      control net) or ``bending`` (``fit="coupled"`` only: each patch's thin-plate bending
      energy, the integral of S_uu^2 + 2 S_uv^2 + S_vv^2 over its window inside [0, 1]^2, in
      closed form; the same penalty at any patch size, so finer layouts pay; ``auto`` then
      searches ``systems.BENDING_LAMBDAS``). Default: ``bending`` where ``patches`` defaults
      to 10x10, ``differences`` otherwise.
    """

    patches: tuple[int, int] | None = None
    overlap: float = 0.25
    degree: tuple[int, int] = (3, 3)
    blend: Blend = "smooth"
    sigma: float = 0.25
    ridge: float = 1e-6
    smoothness: float | Literal["auto", "cv"] | None = None
    param: Param = "bbox"
    normalise: Normalise = "none"
    base: Base | Literal["auto"] = "auto"
    fit: Fit | None = None
    penalty: Penalty | None = None

    def __post_init__(self) -> None:
        canonical = self.param == "canonical"  # its defaults: the measured best (bench/)
        if self.base == "auto":
            object.__setattr__(self, "base", "canonical" if canonical else "none")
        based = canonical or self.base == "canonical"  # a canonical-base fit's defaults
        if self.fit is None:
            object.__setattr__(self, "fit", "coupled" if based else "patch")
        if self.smoothness is None:
            object.__setattr__(self, "smoothness", "cv" if based else 1e-4)
        # the coupled bending fit of the displacement pays from 8 x 8 (cpu-accuracy-v4, -v6)
        # and with cv's choice most at 10 x 10 (cpu-accuracy-v8-real)
        finer = self.base == "canonical" and self.fit == "coupled"
        if self.patches is None:
            object.__setattr__(self, "patches", (10, 10) if finer else (4, 4))
        if self.penalty is None:
            object.__setattr__(self, "penalty", "bending" if finer else "differences")
        object.__setattr__(self, "patches", _pair(self.patches, "patches"))
        object.__setattr__(self, "degree", _pair(self.degree, "degree"))
        object.__setattr__(self, "overlap", float(self.overlap))
        PatchLayout(*self.patches, self.overlap)  # validates patches and overlap
        if not all(1 <= d <= MAX_DEGREE for d in self.degree):
            raise ConfigError(f"degree must be 1..{MAX_DEGREE} per direction, got {self.degree}")
        choices = (
            ("blend", BLENDS),
            ("param", PARAMS),
            ("normalise", NORMALISES),
            ("base", BASES),
            ("fit", FITS),
            ("penalty", PENALTIES),
        )
        for name, allowed in choices:
            if getattr(self, name) not in allowed:
                raise ConfigError(
                    f"{name} must be one of {', '.join(allowed)}, got {getattr(self, name)!r}"
                )
        if self.base == "canonical" and self.param == "given":
            raise ConfigError(
                "base='canonical' needs param='canonical' or 'bbox' (got 'given'): the base is "
                "the canonical face in its own UV; use base='none'"
            )
        if self.penalty == "bending" and self.fit != "coupled":
            raise ConfigError(
                "penalty='bending' needs fit='coupled' (the per-patch kernels weigh second "
                "differences of the control net)"
            )
        if not (np.isfinite(self.sigma) and self.sigma > 0):
            raise ConfigError(f"sigma must be > 0, got {self.sigma}")
        for name in ("ridge", "smoothness"):
            value = getattr(self, name)
            if name == "smoothness" and value in SMOOTHINGS:
                continue
            if isinstance(value, str):
                choices = ", auto or cv" if name == "smoothness" else ""
                raise ConfigError(f"{name} must be a number{choices}, got {value!r}")
            if not (np.isfinite(value) and value >= 0):
                raise ConfigError(f"{name} must be >= 0, got {value}")
            object.__setattr__(self, name, float(value))
        if self.ridge == 0:
            raise ConfigError(
                "ridge must be > 0: it keeps patches with few or no landmarks finite; use a tiny "
                "value such as 1e-9 for the paper's plain least squares"
            )

    @classmethod
    def paper(cls, **overrides) -> FitConfig:
        """The paper's construction as written: Gaussian blend, no smoothness, a tiny ridge, no
        base, each patch fitted alone."""
        paper = {"blend": "gaussian", "smoothness": 0.0, "ridge": 1e-9, "base": "none"}
        return cls(**{**paper, "fit": "patch", **overrides})

    @property
    def rendered(self) -> bool:
        """Whether maps are the canonical-base surface rendered over each face's x-y box."""
        return self.param == "bbox" and self.base == "canonical"

    @property
    def layout(self) -> PatchLayout:
        return PatchLayout(self.patches[0], self.patches[1], self.overlap)

    @property
    def coefficients(self) -> int:
        """(p + 1) * (q + 1), control points per patch and coordinate."""
        return (self.degree[0] + 1) * (self.degree[1] + 1)

    def to_dict(self) -> dict:
        return {
            k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()
        }

    @classmethod
    def from_dict(cls, values: dict) -> FitConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(values) - known
        if unknown:
            raise ConfigError(f"unknown FitConfig fields: {', '.join(sorted(unknown))}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})


@dataclass(frozen=True)
class GridSpec:
    """An H x W evaluation grid over [0, 1]^2 at pixel centres.

    Row i, column j samples u = (j + 0.5) / W, v = 1 - (i + 0.5) / H: row 0 is the top of the
    face (v up, like the image it came from), so maps display upright.
    """

    height: int = 256
    width: int = field(default=-1)

    def __post_init__(self) -> None:
        if self.width == -1:
            object.__setattr__(self, "width", self.height)
        if not (1 <= self.height <= 16384 and 1 <= self.width <= 16384):
            raise ConfigError(f"grid must be 1..16384 per side, got {self.height}x{self.width}")

    @property
    def shape(self) -> tuple[int, int]:
        return self.height, self.width

    def axes(self) -> tuple[np.ndarray, np.ndarray]:
        """(u of each column (W,), v of each row (H,)), float64."""
        u = (np.arange(self.width) + 0.5) / self.width
        v = 1.0 - (np.arange(self.height) + 0.5) / self.height
        return u, v


def parse_channels(channels: str | tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """Validate channel names (``all`` expands to every channel); returns a tuple."""
    names = channels.split(",") if isinstance(channels, str) else list(channels)
    names = [n.strip() for n in names if n.strip()]
    if names == ["all"]:
        return tuple(CHANNELS)
    bad = [n for n in names if n not in CHANNELS]
    if bad or not names:
        raise ConfigError(
            f"unknown channels {bad or names}: choose from {', '.join(CHANNELS)} or 'all'"
        )
    return tuple(dict.fromkeys(names))
