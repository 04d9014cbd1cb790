"""Extract the bundled sample landmarks from scikit-image's astronaut photograph.

Run in a virtual environment with the mediapipe extra (mediapipe 0.10.21 pins numpy<2):

    python3 -m venv mp-env
    mp-env/bin/pip install ".[mediapipe]" scikit-image
    mp-env/bin/python scripts/extract_sample_landmarks.py

Writes ``bezier_batch/data/astronaut_landmarks.npy``: (468, 3) float64, MediaPipe's normalised
image coordinates (x right, y down in [0, 1] of the 512x512 image, z relative depth). The same
extraction from a file: ``bezier-batch landmarks astronaut.png -o astronaut.npz``.
"""

from pathlib import Path

import numpy as np
from skimage import data

from bezier_batch.extract import FaceMesh

OUT = Path(__file__).resolve().parent.parent / "bezier_batch" / "data" / "astronaut_landmarks.npy"


def main() -> None:
    with FaceMesh(max_faces=1) as mesh:
        faces = mesh.landmarks(data.astronaut())  # (512, 512, 3) uint8 RGB, public domain
    if not len(faces):
        raise SystemExit("MediaPipe found no face in the astronaut photograph")
    points = faces[0]
    assert points.shape == (468, 3), points.shape
    np.save(OUT, points)
    print(
        f"wrote {OUT}: {points.shape}, x {points[:, 0].min():.3f}..{points[:, 0].max():.3f}, "
        f"y {points[:, 1].min():.3f}..{points[:, 1].max():.3f}"
    )


if __name__ == "__main__":
    main()
