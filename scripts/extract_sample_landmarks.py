"""Extract the bundled sample landmarks from scikit-image's astronaut photograph.

Run in a separate virtual environment (mediapipe pins numpy<2):

    python -m venv /tmp/mpenv
    /tmp/mpenv/bin/pip install mediapipe==0.10.21 scikit-image
    /tmp/mpenv/bin/python scripts/extract_sample_landmarks.py

Writes ``bezier_batch/data/astronaut_landmarks.npy``: (468, 3) float64, MediaPipe's normalised
image coordinates (x right, y down in [0, 1] of the 512x512 image, z relative depth).
"""

from pathlib import Path

import mediapipe as mp
import numpy as np
from skimage import data

OUT = Path(__file__).resolve().parent.parent / "bezier_batch" / "data" / "astronaut_landmarks.npy"


def main() -> None:
    image = data.astronaut()  # (512, 512, 3) uint8 RGB, public domain
    with mp.solutions.face_mesh.FaceMesh(
        static_image_mode=True, max_num_faces=1, refine_landmarks=False
    ) as mesh:
        result = mesh.process(image)
    if not result.multi_face_landmarks:
        raise SystemExit("MediaPipe found no face in the astronaut photograph")
    marks = result.multi_face_landmarks[0].landmark
    points = np.array([[p.x, p.y, p.z] for p in marks], dtype=np.float64)
    assert points.shape == (468, 3), points.shape
    np.save(OUT, points)
    print(
        f"wrote {OUT}: {points.shape}, x {points[:, 0].min():.3f}..{points[:, 0].max():.3f}, "
        f"y {points[:, 1].min():.3f}..{points[:, 1].max():.3f}"
    )


if __name__ == "__main__":
    main()
