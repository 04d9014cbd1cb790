"""PNG previews drawn with NumPy and Pillow (the panels, the contact sheet) and matplotlib
(``render_mesh``).

Panels, each ``PANEL_PIXELS`` square, side by side in one PNG (``render``):

- ``photo``: the paper's Fig. 1, the photograph with the landmarks and the fitted surface's net
  lines drawn over it (needs a ``Photo``);
- ``landmarks``: Fig. 2, the landmarks' 3-D distribution in the centred frame;
- ``surface``: Fig. 3, the surface with its structured net lines and the landmarks;
- ``depth``: the colour-mapped depth (or UV displacement) map with a colour bar.

The 3-D panels are an orthographic projection from ``VIEW`` rasterised here (a z-buffer of the
surface's samples, net lines hidden where the surface covers them): about 50 ms a face, where
matplotlib's 3-D axes took over half a second. ``render_mesh`` shades a written mesh file (the
GLB scene's surface and net lines) and ``contact_sheet`` tiles a batch's previews into one
picture.
"""

from __future__ import annotations

import functools
import io
import zlib
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .atomic import write_bytes

PANELS = ("photo", "landmarks", "surface", "depth")
FACE_PANELS = ("landmarks", "surface", "depth")
DPI = 100
PANEL_INCHES = 5.0
PANEL_PIXELS = int(DPI * PANEL_INCHES)
LIGHT = np.array([0.3, 0.5, 1.0]) / np.linalg.norm([0.3, 0.5, 1.0])
VIEW = {"elev": 10, "azim": 20, "vertical_axis": "y"}  # front-left, x right, y up
#: a panel's drawing area (left, top, right, bottom), below the figure's and the panel's titles
AREA = (20, 90, PANEL_PIXELS - 20, PANEL_PIXELS - 30)
BLUE, RED, CYAN, GREY = (31, 119, 180), (214, 39, 40), (23, 190, 207), (200, 200, 200)
#: the 12 edges of a box whose corner c has axis a at its high end when bit a of c is set
BOX_EDGES = [(a, a | 1 << axis) for a in range(8) for axis in range(3) if not a >> axis & 1]
MAX_SQUARE = 10  # pixels: the widest square a surface sample is drawn as
#: zlib level and strategy: level 6 took longer than the drawing and saved a fifth of the bytes;
#: run-length matches (Z_RLE) a quarter faster than the default strategy, as small
PNG_ZLIB = {"compress_level": 1, "compress_type": zlib.Z_RLE}


@dataclass(frozen=True)
class Photo:
    """The photograph a face's landmarks were found on.

    ``image``: a file path or an (H, W), (H, W, 3) or (H, W, 4) array; ``landmarks``: (L, 2) or
    (L, 3) in MediaPipe's normalised image coordinates (x right, y down, [0, 1] of the image),
    in the same order as the fitted landmarks.
    """

    image: str | Path | np.ndarray
    landmarks: np.ndarray

    def pixels(self) -> np.ndarray:
        """The image as an (H, W[, C]) array."""
        if isinstance(self.image, np.ndarray):
            image = self.image
        else:
            from PIL import Image

            with Image.open(self.image) as opened:
                image = np.asarray(opened.convert("RGB"))
        if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (3, 4)):
            raise ValueError(
                f"photo must be an (H, W), (H, W, 3) or (H, W, 4) image, got shape {image.shape}"
            )
        return image


def render(
    panels: Sequence[str],
    maps: dict[str, np.ndarray],
    landmarks: np.ndarray,
    *,
    title: str | None = None,
    photo: Photo | None = None,
    depth_label: str = "depth",
    net_every: int = 8,
) -> bytes:
    """PNG bytes of ``panels`` side by side, (PANEL_PIXELS, n * PANEL_PIXELS) pixels.

    maps: position (H, W, 3), depth, mask (H, W) on one grid, and normal (H, W, 3) if known
    (else the surface panel takes them from the positions' differences); landmarks (L, 3)
    prepared (centred frame, y up); photo: required by the ``photo`` panel. Samples outside the
    mask or not finite are left out.
    """
    from PIL import Image, ImageDraw

    bad = [p for p in panels if p not in PANELS]
    if bad or not panels:
        raise ValueError(f"unknown panels {bad or list(panels)}: choose from {', '.join(PANELS)}")
    if "photo" in panels and photo is None:
        raise ValueError("the photo panel needs the photograph: pass photo=Photo(image, landmarks)")
    with np.errstate(all="ignore"):
        position = np.asarray(maps["position"], np.float64)
        inside = (np.asarray(maps["mask"]) > 0.5) & np.isfinite(position).all(axis=-1)
        position = np.where(inside[..., None], position, np.nan)
        landmarks = np.asarray(landmarks, np.float64)
        sheet = Image.new("RGB", (len(panels) * PANEL_PIXELS, PANEL_PIXELS), "white")
        for index, panel in enumerate(panels):
            canvas = Image.new("RGB", (PANEL_PIXELS, PANEL_PIXELS), "white")
            if panel == "photo":
                _draw_photo(canvas, photo, position, landmarks, net_every)
            elif panel == "landmarks":
                _draw_landmarks(canvas, landmarks)
            elif panel == "surface":
                normal = maps["normal"] if "normal" in maps else grid_normals(position)
                _draw_surface(canvas, position, normal, landmarks, net_every)
            else:
                depth = np.where(inside, np.asarray(maps["depth"], np.float64), np.nan)
                _draw_depth(canvas, depth, depth_label)
            sheet.paste(canvas, (index * PANEL_PIXELS, 0))
        if title:
            ImageDraw.Draw(sheet).text(
                (sheet.width / 2, 22), title, fill="black", font=_font(17), anchor="mm"
            )
    buffer = io.BytesIO()
    sheet.save(buffer, format="PNG", **PNG_ZLIB)
    return buffer.getvalue()


def write(
    path: str | Path,
    maps: dict[str, np.ndarray],
    landmarks: np.ndarray,
    title: str,
    *,
    photo: Photo | None = None,
    depth_label: str = "depth",
) -> None:
    """One face's preview: Fig. 1 when ``photo`` is given, then Fig. 2, Fig. 3 and the depth."""
    panels = (("photo",) if photo is not None else ()) + FACE_PANELS
    data = render(panels, maps, landmarks, title=title, photo=photo, depth_label=depth_label)
    write_bytes(path, data)


def render_mesh(path: str | Path, title: str | None = None) -> bytes:
    """PNG bytes (PANEL_PIXELS square) of a mesh file: its surface shaded by a fixed light and,
    in a GLB scene, its net lines (blue) and control nets (orange)."""
    import trimesh
    from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

    loaded = trimesh.load(path, force="scene")
    surfaces = [g for g in loaded.geometry.values() if isinstance(g, trimesh.Trimesh)]
    if not surfaces:
        raise ValueError(f"{path} holds no triangle mesh to render")
    surface = loaded.geometry.get("surface", surfaces[0])
    triangles = surface.triangles
    shade = np.clip(surface.face_normals @ LIGHT, 0.0, 1.0)
    with _figure(1) as fig:
        ax = fig.add_subplot(projection="3d")
        ax.computed_zorder = False  # the net lines over the surface
        colours = _pyplot().get_cmap("bone")(0.25 + 0.7 * shade)
        ax.add_collection3d(
            Poly3DCollection(triangles, facecolors=colours, edgecolors=colours, linewidths=0.2)
        )
        drawn = [surface.vertices]
        for name, colour, width in (
            ("net_lines", "tab:blue", 0.6),
            ("control_net", "tab:orange", 0.8),
        ):
            lines = loaded.geometry.get(name)
            if lines is not None:
                pairs = np.asarray(lines.vertices).reshape(-1, 2, 3)  # glTF LINES: vertex pairs
                ax.add_collection3d(Line3DCollection(pairs, colors=colour, linewidths=width))
                drawn.append(lines.vertices)
        _frame(ax, np.concatenate(drawn))
        if title:
            ax.set_title(title)
        return _png(fig)


def contact_sheet(
    png_paths: Sequence[str | Path],
    out_path: str | Path,
    *,
    columns: int | None = None,
    tile_width: int = 480,
    title: str | None = None,
) -> Path:
    """Tile PNGs (each scaled to ``tile_width``, its file stem written below) into one PNG,
    written atomically; ``columns`` defaults to a near-square grid. Returns ``out_path``."""
    from PIL import Image, ImageDraw

    if not png_paths:
        raise ValueError("contact_sheet needs at least one PNG")
    thumbs = []
    for path in png_paths:
        with Image.open(path) as image:
            scale = tile_width / image.width
            size = (tile_width, max(1, round(image.height * scale)))
            thumbs.append(
                (Path(path).stem, image.convert("RGB").resize(size, Image.LANCZOS, reducing_gap=2))
            )
    columns = columns or int(np.ceil(np.sqrt(len(thumbs))))
    rows = int(np.ceil(len(thumbs) / columns))
    label, top = 18, (28 if title else 0)
    height = max(t.height for _, t in thumbs) + label
    sheet = Image.new("RGB", (columns * tile_width, top + rows * height), "white")
    draw = ImageDraw.Draw(sheet)
    if title:
        draw.text((6, 6), title, fill="black")
    for index, (name, thumb) in enumerate(thumbs):
        x, y = (index % columns) * tile_width, top + (index // columns) * height
        sheet.paste(thumb, (x, y))
        draw.text((x + 4, y + thumb.height + 2), name, fill="black")
    buffer = io.BytesIO()
    sheet.save(buffer, format="PNG", **PNG_ZLIB)
    write_bytes(out_path, buffer.getvalue())
    return Path(out_path)


def _draw_photo(canvas, photo: Photo, position: np.ndarray, landmarks: np.ndarray, every: int):
    """Fig. 1: the photograph around the face, its landmarks and the surface's net lines mapped
    into it."""
    from PIL import Image, ImageDraw

    image = _as_rgb(photo.pixels())
    found = np.asarray(photo.landmarks, np.float64)
    if found.ndim != 2 or found.shape[1] not in (2, 3) or len(found) < len(landmarks):
        raise ValueError(
            f"photo landmarks must be (L, 2) or (L, 3) with L >= {len(landmarks)} (the fitted "
            f"landmarks, same order), got shape {found.shape}"
        )
    height, width = image.shape[:2]
    pixel = found[: len(landmarks), :2] * (width, height)
    draw = _title(canvas, "photograph, landmarks and net lines")
    if not (np.isfinite(pixel).all() and np.isfinite(landmarks[:, :2]).all()):
        _note(draw, "landmarks not finite")
        return
    # the face and half its size around it, inside the image
    low, high = pixel.min(axis=0), pixel.max(axis=0)
    margin = 0.5 * (high - low).max()
    x0, y0 = np.maximum(0, np.floor(low - margin)).astype(int)
    x1, y1 = np.minimum((width, height), np.ceil(high + margin)).astype(int)
    if x1 <= x0 or y1 <= y0:
        _note(draw, "the landmarks lie outside the photograph")
        return
    left, top, right, bottom = AREA
    scale = min((right - left) / (x1 - x0), (bottom - top) / (y1 - y0))
    size = (max(1, round((x1 - x0) * scale)), max(1, round((y1 - y0) * scale)))
    at = (left + (right - left - size[0]) // 2, top + (bottom - top - size[1]) // 2)
    crop = Image.fromarray(image[y0:y1, x0:x1]).resize(size, Image.BILINEAR)
    canvas.paste(crop, at)
    draw = ImageDraw.Draw(canvas)

    def to_panel(xy: np.ndarray) -> np.ndarray:
        return (xy - (x0, y0)) * scale + at

    # The prepared frame is the image's, flipped in y, shifted and scaled: fit each axis.
    to_x = np.polyfit(landmarks[:, 0], pixel[:, 0], 1)
    to_y = np.polyfit(landmarks[:, 1], pixel[:, 1], 1)
    for line in _net_lines(position, every):
        xy = np.stack([np.polyval(to_x, line[:, 0]), np.polyval(to_y, line[:, 1])], axis=-1)
        _polyline(draw, to_panel(xy), np.isfinite(line).all(axis=-1), CYAN)
    _dots(draw, to_panel(pixel), [RED] * len(pixel), 1.2)


def _draw_landmarks(canvas, landmarks: np.ndarray) -> None:
    """Fig. 2: the landmarks in the centred frame, coloured by z, inside their bounding box,
    with the axes' directions and the box's size."""
    draw = _title(canvas, f"{len(landmarks)} landmarks, centred")
    finite = landmarks[np.isfinite(landmarks).all(axis=1)]
    if not len(finite):
        _note(draw, "no finite landmark")
        return
    low, high = finite.min(axis=0), finite.max(axis=0)
    corners = np.array([[(low, high)[(c >> a) & 1][a] for a in range(3)] for c in range(8)])
    project = _Projection(corners, shrink=0.85)
    box = project(corners)
    for a, b in BOX_EDGES:
        draw.line([tuple(box[a, :2]), tuple(box[b, :2])], fill=GREY, width=1)
    screen = project(finite)
    order = np.argsort(screen[:, 2])  # far to near
    z = finite[:, 2]
    colours = colour_map("viridis", (z - low[2]) / max(high[2] - low[2], 1e-300))
    _dots(draw, screen[order, :2], colours[order], 2.3)
    origin = np.array([AREA[0] + 30, AREA[3] - 10])
    for axis, name in enumerate("xyz"):
        tip = origin + 28 * project.directions[axis]
        draw.line([tuple(origin), tuple(tip)], fill="black", width=2)
        draw.text(tuple(tip + 9 * project.directions[axis]), name, "black", _font(13), "mm")
    extent = ", ".join(f"{name} {size:.3g}" for name, size in zip("xyz", high - low, strict=True))
    draw.text((AREA[2], AREA[3] + 12), f"size {extent}", "dimgray", _font(12), "rm")


def _draw_surface(
    canvas, position: np.ndarray, normal: np.ndarray, landmarks: np.ndarray, every: int
) -> None:
    """Fig. 3: the surface (H, W, 3; NaN outside), shaded by its normals (H, W, 3), with its
    structured net lines (hidden behind the surface) and the landmarks (L, 3) over it."""
    draw = _title(canvas, "surface with net lines")
    inside = np.isfinite(position).all(axis=-1)
    if not inside.any():
        _note(draw, "no finite surface")
        return
    project = _Projection(position[inside])
    screen = np.full(position.shape, np.nan)
    screen[inside] = project(position[inside])
    shade = np.nan_to_num(np.asarray(normal, np.float64)[inside] @ LIGHT).clip(0, 1)
    depth = _splat(canvas, screen, inside, colour_map("bone", 0.3 + 0.65 * shade))
    span = np.ptp(screen[inside][:, 2])
    for line in _net_lines(screen, every):
        x, y = np.rint(line[:, 0]), np.rint(line[:, 1])
        seen = np.isfinite(line).all(axis=-1) & (x >= 0) & (x < canvas.width)
        seen &= (y >= 0) & (y < canvas.height)
        ix, iy = np.where(seen, x, 0).astype(int), np.where(seen, y, 0).astype(int)
        seen &= line[:, 2] >= depth[iy, ix] - 0.02 * span  # not behind the surface
        _polyline(draw, line[:, :2], seen, BLUE)
    marks = landmarks[np.isfinite(landmarks).all(axis=1)]
    _dots(draw, project(marks)[:, :2], [RED] * len(marks), 1.3)


def _draw_depth(canvas, depth: np.ndarray, label: str) -> None:
    """The depth map (H, W; NaN outside the mask), colour-mapped, u right and v up, with a
    colour bar."""
    from PIL import Image

    draw = _title(canvas, f"{label} (z toward the camera)")
    finite = depth[np.isfinite(depth)]
    if not len(finite):
        _note(draw, "no finite depth")
        return
    low, high = float(finite.min()), float(finite.max())
    left, top, side = 60, AREA[1] + 10, 330
    colours = colour_map("viridis", (depth - low) / max(high - low, 1e-300))
    colours[~np.isfinite(depth)] = 255
    image = Image.fromarray(colours).resize((side, side), Image.BILINEAR)
    canvas.paste(image, (left, top))
    draw.rectangle((left - 1, top - 1, left + side, top + side), outline="black")
    for value in (0.0, 0.5, 1.0):
        x, y = left + value * side, top + (1 - value) * side
        draw.line([(x, top + side), (x, top + side + 4)], fill="black")
        draw.text((x, top + side + 6), f"{value:g}", "black", _font(12), "mt")
        draw.line([(left - 5, y), (left, y)], fill="black")
        draw.text((left - 7, y), f"{value:g}", "black", _font(12), "rm")
    draw.text((left + side / 2, top + side + 24), "u", "black", _font(14), "mt")
    draw.text((left - 36, top + side / 2), "v", "black", _font(14), "mm")
    bar = left + side + 25
    ramp = colour_map("viridis", np.linspace(1, 0, side))[:, None].repeat(16, axis=1)
    canvas.paste(Image.fromarray(ramp), (bar, top))
    draw.rectangle((bar - 1, top - 1, bar + 16, top + side), outline="black")
    for tick in round_ticks(low, high):
        y = top + (high - tick) / max(high - low, 1e-300) * (side - 1)
        draw.line([(bar + 16, y), (bar + 20, y)], fill="black")
        draw.text((bar + 23, y), f"{tick:.3g}", "black", _font(12), "lm")


def grid_normals(position: np.ndarray) -> np.ndarray:
    """Unit normals (H, W, 3) of a surface sampled on a grid (H, W, 3; NaN outside, row 0 at
    the top) from its differences: central inside, one-sided at the border and the mask's
    edge; NaN where a sample has no neighbour across a row or a column."""
    tangents = []
    for axis in (0, 1):
        step = np.diff(position, axis=axis)
        pad = [(0, 0)] * 3
        pad[axis] = (1, 0)
        back = np.pad(step, pad, constant_values=np.nan)
        pad[axis] = (0, 1)
        ahead = np.pad(step, pad, constant_values=np.nan)
        tangents.append(
            np.where(np.isnan(back), ahead, np.where(np.isnan(ahead), back, back + ahead))
        )
    normal = np.cross(*tangents)  # down the rows x along the columns: toward the camera
    with np.errstate(invalid="ignore", divide="ignore"):
        return normal / np.linalg.norm(normal, axis=-1, keepdims=True)


class _Projection:
    """The orthographic view ``VIEW`` of 3-D points, scaled to fit ``points`` (N, 3) into a
    panel's drawing area (``shrink`` of it, centred), true to scale. Calling it maps (N, 3)
    points to (N, 3) pixels: x right, y down, and depth toward the camera (pixels)."""

    def __init__(self, points: np.ndarray, shrink: float = 0.95):
        azim, elev = np.radians(VIEW["azim"]), np.radians(VIEW["elev"])
        toward = np.array([np.sin(azim) * np.cos(elev), np.sin(elev), np.cos(azim) * np.cos(elev)])
        right = np.array([np.cos(azim), 0.0, -np.sin(azim)])
        self.rotation = np.stack([right, np.cross(toward, right), toward])
        flat = points @ self.rotation.T
        low, high = flat.min(axis=0), flat.max(axis=0)
        left, top, r, bottom = AREA
        self.scale = shrink * min((r - left) / max(high[0] - low[0], 1e-300),
                                  (bottom - top) / max(high[1] - low[1], 1e-300))  # fmt: skip
        self.centre = (low + high) / 2
        self.at = np.array([(left + r) / 2, (top + bottom) / 2, 0.0])
        #: each axis's unit direction on the screen (3, 2), y down
        self.directions = self.rotation[:2].T * (1, -1)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        return (points @ self.rotation.T - self.centre) * self.scale * (1, -1, 1) + self.at


def _splat(canvas, screen: np.ndarray, inside: np.ndarray, colours: np.ndarray) -> np.ndarray:
    """Draw a surface's samples ``screen`` (H, W, 3: pixels and depth; ``inside`` (H, W) the
    drawn ones, ``colours`` (n, 3) uint8 theirs) as squares just wide enough to close the gaps
    to their grid neighbours, the nearest sample winning each pixel; returns the depth buffer
    (the canvas's height, width; -inf where nothing was drawn)."""
    from PIL import Image

    sizes = (np.floor(_reach(screen[..., :2])) + 1).clip(1, MAX_SQUARE)[inside].astype(np.intp)
    points = screen[inside]
    corner = np.rint(points[:, :2]).astype(np.intp) - (sizes[:, None] - 1) // 2
    fits = (corner >= 0).all(axis=1) & (corner[:, 0] + sizes <= canvas.width)
    fits &= corner[:, 1] + sizes <= canvas.height
    pixels, sources = [], []
    for size in np.unique(sizes):
        chosen = np.flatnonzero((sizes == size) & fits)
        block = (np.arange(size)[:, None] * canvas.width + np.arange(size)).ravel()
        start = corner[chosen, 1] * canvas.width + corner[chosen, 0]
        pixels.append((start[:, None] + block).ravel())
        sources.append(np.repeat(chosen, len(block)))
    pixel, source = np.concatenate(pixels), np.concatenate(sources)
    depth = np.full(canvas.width * canvas.height, -np.inf)
    np.maximum.at(depth, pixel, points[source, 2])
    nearest = points[source, 2] >= depth[pixel]
    rgb = np.asarray(canvas).reshape(-1, 3).copy()
    rgb[pixel[nearest]] = colours[source[nearest]]
    canvas.paste(Image.fromarray(rgb.reshape(canvas.height, canvas.width, 3)))
    return depth.reshape(canvas.height, canvas.width)


def _reach(xy: np.ndarray) -> np.ndarray:
    """(H, W): the largest Chebyshev distance in pixels from each sample of ``xy`` (H, W, 2) to
    its 8 grid neighbours (NaN neighbours ignored; 0 with none). Rounded to pixels, neighbours
    lie at most floor(reach) + 1 apart: squares that wide leave no gap inside a grid cell."""
    reach = np.zeros(xy.shape[:2])
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        a = xy[: xy.shape[0] - dy, max(0, -dx) : xy.shape[1] - max(0, dx)]
        b = xy[dy:, max(0, dx) : xy.shape[1] + min(0, dx) or None]
        step = np.abs(a - b)
        step = np.nan_to_num(np.maximum(step[..., 0], step[..., 1]))
        here = reach[: xy.shape[0] - dy, max(0, -dx) : xy.shape[1] - max(0, dx)]
        there = reach[dy:, max(0, dx) : xy.shape[1] + min(0, dx) or None]
        np.maximum(here, step, out=here)
        np.maximum(there, step, out=there)
    return reach


def _net_lines(grid: np.ndarray, every: int) -> Iterator[np.ndarray]:
    """Every ``every``-th row and column of a grid (H, W, C): the structured net lines."""
    yield from grid[::every]
    yield from grid.swapaxes(0, 1)[::every]


def _polyline(draw, xy: np.ndarray, keep: np.ndarray, colour) -> None:
    """Draw the runs of consecutive points (N, 2) where ``keep`` (N,) holds."""
    edges = np.flatnonzero(np.diff(np.concatenate([[False], keep, [False]]).astype(np.int8)))
    for start, stop in zip(edges[::2], edges[1::2], strict=True):
        if stop - start > 1:
            draw.line(xy[start:stop].ravel().tolist(), fill=colour, width=1)


def _dots(draw, xy: np.ndarray, colours, radius: float) -> None:
    """Filled discs at (N, 2) pixels, in order, each its colour (N RGB triples)."""
    for (x, y), colour in zip(xy, colours, strict=True):
        draw.ellipse((x - radius, y - radius, x + radius, y + radius), fill=tuple(colour))


def _title(canvas, text: str):
    """Write a panel's title; returns its ImageDraw."""
    from PIL import ImageDraw

    draw = ImageDraw.Draw(canvas)
    draw.text((canvas.width / 2, 62), text, "black", _font(15), "mm")
    return draw


def _note(draw, text: str) -> None:
    """Say in the drawing area why a panel is empty."""
    left, top, right, bottom = AREA
    draw.text(((left + right) / 2, (top + bottom) / 2), text, "dimgray", _font(14), "mm")


def round_ticks(low: float, high: float, count: int = 5, integer: bool = False) -> list[float]:
    """Up to about ``count`` round values (whole numbers if ``integer``) in [low, high]
    (matplotlib's tick choice)."""
    from matplotlib.ticker import MaxNLocator

    ticks = MaxNLocator(count, integer=integer).tick_values(low, high)
    return [float(t) for t in ticks if low <= t <= high]


@functools.cache
def _lut(name: str) -> np.ndarray:
    """A matplotlib colour map as a (256, 3) uint8 table."""
    import matplotlib

    return (
        (matplotlib.colormaps[name](np.linspace(0, 1, 256))[:, :3] * 255).round().astype(np.uint8)
    )


def colour_map(name: str, values: np.ndarray) -> np.ndarray:
    """Colours (..., 3) uint8 of ``values`` in [0, 1] (clipped; NaN as 0)."""
    index = np.nan_to_num(np.asarray(values, np.float64) * 255).clip(0, 255)
    return _lut(name)[index.astype(np.int64)]


@functools.cache
def _font(size: int):
    """matplotlib's DejaVu Sans (shipped with it) at ``size`` pixels."""
    import matplotlib
    from PIL import ImageFont

    return ImageFont.truetype(
        str(Path(matplotlib.get_data_path(), "fonts/ttf/DejaVuSans.ttf")), size
    )


def _as_rgb(image: np.ndarray) -> np.ndarray:
    """An (H, W[, 3 or 4]) image as (H, W, 3) uint8 (floats taken as [0, 1], alpha dropped)."""
    if np.issubdtype(image.dtype, np.floating):
        image = np.nan_to_num(image).clip(0, 1) * 255
    image = np.asarray(image).clip(0, 255).astype(np.uint8)
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)
    return np.ascontiguousarray(image[..., :3])


def _frame(ax, points: np.ndarray) -> None:
    """A 3-D axes looking at ``points`` (N, 3) from the front-left, true to scale, no axes."""
    low, high = np.nanmin(points, axis=0), np.nanmax(points, axis=0)
    ax.set_xlim(low[0], high[0])
    ax.set_ylim(low[1], high[1])
    ax.set_zlim(low[2], high[2])
    ax.view_init(**VIEW)
    ax.set_box_aspect(np.nan_to_num(high - low, nan=1.0) + 1e-9)
    ax.set_axis_off()


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


@contextmanager
def _figure(panels: int) -> Iterator:
    """A matplotlib figure ``panels`` panels wide, closed however its drawing ends."""
    plt = _pyplot()
    fig = plt.figure(figsize=(PANEL_INCHES * panels, PANEL_INCHES), dpi=DPI)
    try:
        yield fig
    finally:
        plt.close(fig)


def _png(fig) -> bytes:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    return buffer.getvalue()
