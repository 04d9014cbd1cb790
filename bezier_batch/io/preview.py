"""PNG previews through matplotlib: the paper's Fig. 3 beside a colour-mapped depth map."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from .atomic import write_bytes


def figure_png(
    maps: dict[str, np.ndarray],
    landmarks: np.ndarray,
    title: str,
    net_every: int = 8,
    dpi: int = 100,
) -> bytes:
    """PNG bytes: left, the surface with its structured net lines and the landmarks (Fig. 3);
    right, the depth map with a colour bar. maps: position (H, W, 3), depth, mask (H, W)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    inside = maps["mask"] > 0.5
    position = np.where(inside[..., None], maps["position"], np.nan)
    fig = plt.figure(figsize=(11, 5), dpi=dpi)
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    x, y, z = (position[..., i] for i in range(3))
    ax.plot_surface(
        x, y, z, cmap="bone", linewidth=0, antialiased=True, alpha=0.9, rstride=1, cstride=1
    )
    for line in position[::net_every]:
        ax.plot(line[:, 0], line[:, 1], line[:, 2], color="tab:blue", lw=0.6)
    for line in position.swapaxes(0, 1)[::net_every]:
        ax.plot(line[:, 0], line[:, 1], line[:, 2], color="tab:blue", lw=0.6)
    ax.scatter(*landmarks.T, s=2, color="tab:red", depthshade=False)
    ax.view_init(elev=20, azim=-25, vertical_axis="y")
    ax.set_box_aspect(
        np.nan_to_num(np.nanmax(position, (0, 1)) - np.nanmin(position, (0, 1)), nan=1.0) + 1e-9
    )
    ax.set_title("surface with net lines")
    ax.set_axis_off()
    depth = np.where(inside, maps["depth"], np.nan)
    ax2 = fig.add_subplot(1, 2, 2)
    image = ax2.imshow(depth, cmap="viridis", extent=(0, 1, 0, 1))
    ax2.set_xlabel("u")
    ax2.set_ylabel("v")
    ax2.set_title("depth (z toward the camera)")
    fig.colorbar(image, ax=ax2, shrink=0.8)
    fig.suptitle(title)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    plt.close(fig)
    return buffer.getvalue()


def write(path: str | Path, maps: dict[str, np.ndarray], landmarks: np.ndarray, title: str) -> None:
    write_bytes(path, figure_png(maps, landmarks, title))
