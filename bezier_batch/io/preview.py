"""PNG previews through matplotlib (figures) and Pillow (the contact sheet).

Panels, each ``PANEL_PIXELS`` square, side by side in one PNG (``render``):

- ``photo``: the paper's Fig. 1, the photograph with the landmarks and the fitted surface's net
  lines drawn over it (needs a ``Photo``);
- ``landmarks``: Fig. 2, the landmarks' 3-D distribution in the centred frame;
- ``surface``: Fig. 3, the surface with its structured net lines and the landmarks;
- ``depth``: the colour-mapped depth (or UV displacement) map with a colour bar.

``render_mesh`` shades a written mesh file (the GLB scene's surface and net lines) and
``contact_sheet`` tiles a batch's previews into one picture.
"""

from __future__ import annotations

import io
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

    maps: position, normal (H, W, 3), depth, mask (H, W) on one grid; landmarks (L, 3) prepared
    (centred frame, y up); photo: required by the ``photo`` panel.
    """
    bad = [p for p in panels if p not in PANELS]
    if bad or not panels:
        raise ValueError(f"unknown panels {bad or list(panels)}: choose from {', '.join(PANELS)}")
    if "photo" in panels and photo is None:
        raise ValueError("the photo panel needs the photograph: pass photo=Photo(image, landmarks)")
    with _figure(len(panels)) as fig:
        inside = maps["mask"] > 0.5
        position = np.where(inside[..., None], maps["position"], np.nan)
        for index, panel in enumerate(panels, start=1):
            three_d = {"projection": "3d"} if panel in ("landmarks", "surface") else {}
            ax = fig.add_subplot(1, len(panels), index, **three_d)
            if panel == "photo":
                _draw_photo(ax, photo, position, landmarks, net_every)
            elif panel == "landmarks":
                _draw_landmarks(ax, landmarks)
            elif panel == "surface":
                _draw_surface(ax, position, maps["normal"], landmarks, net_every)
            else:
                _draw_depth(fig, ax, np.where(inside, maps["depth"], np.nan), depth_label)
        if title:
            fig.suptitle(title)
        return _png(fig)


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
            thumbs.append((Path(path).stem, image.convert("RGB").resize(size, Image.LANCZOS)))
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
    sheet.save(buffer, format="PNG")
    write_bytes(out_path, buffer.getvalue())
    return Path(out_path)


def _draw_photo(ax, photo: Photo, position: np.ndarray, landmarks: np.ndarray, every: int):
    """Fig. 1: the photograph around the face, its landmarks and the surface's net lines mapped
    into it."""
    image = photo.pixels()
    height, width = image.shape[:2]
    found = np.asarray(photo.landmarks, np.float64)
    if found.ndim != 2 or found.shape[1] not in (2, 3) or len(found) < len(landmarks):
        raise ValueError(
            f"photo landmarks must be (L, 2) or (L, 3) with L >= {len(landmarks)} (the fitted "
            f"landmarks, same order), got shape {found.shape}"
        )
    pixel = found[: len(landmarks), :2] * (width, height)
    # The prepared frame is the image's, flipped in y, shifted and scaled: fit each axis.
    to_x = np.polyfit(landmarks[:, 0], pixel[:, 0], 1)
    to_y = np.polyfit(landmarks[:, 1], pixel[:, 1], 1)
    ax.imshow(image, cmap="gray" if image.ndim == 2 else None)
    for grid in (position[::every], position.swapaxes(0, 1)[::every]):
        for line in grid:
            xs, ys = np.polyval(to_x, line[:, 0]), np.polyval(to_y, line[:, 1])
            ax.plot(xs, ys, color="tab:cyan", lw=0.6)
    ax.scatter(pixel[:, 0], pixel[:, 1], s=1.5, color="tab:red")
    # the face and half its size around it, inside the image
    low, high = pixel.min(axis=0), pixel.max(axis=0)
    margin = 0.5 * (high - low).max()
    ax.set_xlim(max(0, low[0] - margin), min(width, high[0] + margin))
    ax.set_ylim(min(height, high[1] + margin), max(0, low[1] - margin))
    ax.set_title("photograph, landmarks and net lines")
    ax.set_axis_off()


def _draw_landmarks(ax, landmarks: np.ndarray) -> None:
    """Fig. 2: the landmarks in the centred frame, coloured by z."""
    x, y, z = landmarks.T
    ax.scatter(x, y, z, c=z, cmap="viridis", s=4, depthshade=False)
    ax.view_init(**VIEW)
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")
    ax.set_box_aspect(np.ptp(landmarks, axis=0) + 1e-9)
    ax.locator_params(axis="z", nbins=3)  # the shallow z axis has room for few ticks
    ax.set_title(f"{len(landmarks)} landmarks, centred")


def _draw_surface(
    ax, position: np.ndarray, normal: np.ndarray, landmarks: np.ndarray, every: int
) -> None:
    """Fig. 3: the surface (H, W, 3), shaded by its normals (H, W, 3), with its structured net
    lines and the landmarks (L, 3)."""
    ax.computed_zorder = False  # the net lines and landmarks over the surface, as drawn
    x, y, z = (position[..., i] for i in range(3))
    colours = _pyplot().get_cmap("bone")(0.3 + 0.65 * np.nan_to_num(normal @ LIGHT).clip(0, 1))
    ax.plot_surface(
        x,
        y,
        z,
        facecolors=colours,
        shade=False,
        linewidth=0,
        antialiased=False,
        rstride=2,
        cstride=2,
    )
    for grid in (position[::every], position.swapaxes(0, 1)[::every]):
        for line in grid:
            ax.plot(line[:, 0], line[:, 1], line[:, 2], color="tab:blue", lw=0.6)
    ax.scatter(*landmarks.T, s=2, color="tab:red", depthshade=False)
    _frame(ax, position.reshape(-1, 3))
    ax.set_title("surface with net lines")


def _draw_depth(fig, ax, depth: np.ndarray, label: str) -> None:
    image = ax.imshow(depth, cmap="viridis", extent=(0, 1, 0, 1))
    ax.set_xlabel("u")
    ax.set_ylabel("v")
    ax.set_title(f"{label} (z toward the camera)")
    fig.colorbar(image, ax=ax, shrink=0.8)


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
