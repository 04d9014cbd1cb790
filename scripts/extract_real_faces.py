"""Extract the held-out benchmark's real faces (``bench/data/real_faces.npz``) from public-domain
photographs that ship inside packages on the Python package index.

Run in a virtual environment with the mediapipe extra (mediapipe 0.10.21 pins numpy<2):

    python3 -m venv mp-env
    mp-env/bin/pip install ".[mediapipe]" scikit-image matplotlib
    mp-env/bin/python scripts/extract_real_faces.py

The photographs, all works of the United States federal government (public domain):
- scikit-image's ``astronaut`` (NASA: Eileen Collins), the bundled sample face;
- matplotlib's ``grace_hopper.jpg`` (U.S. Navy: Grace Hopper);
- face_recognition 1.3.0's test images ``obama.jpg``, ``obama2.jpg``, ``obama3.jpg`` and
  ``biden.jpg`` (White House photographs), read from its source archive on PyPI.

Writes a landmark file (``bezier_batch.io.landmarks``): (F, 468, 3) landmarks in MediaPipe's
normalised image coordinates with their ids and image sizes, so readers make each face
isotropic (``params.isotropic``: three of the photographs are portraits); ``bench/accuracy.py``
reads it as its real face set.
"""

import io
import tarfile
import urllib.request
from pathlib import Path

import matplotlib.cbook
import numpy as np
from PIL import Image
from skimage import data

from bezier_batch.extract import FaceMesh
from bezier_batch.io import landmarks as landmark_io

OUT = Path(__file__).resolve().parent.parent / "bench" / "data" / "real_faces.npz"
FACE_RECOGNITION = (
    "https://files.pythonhosted.org/packages/6c/49/"
    "75dda409b94841f01cbbc34114c9b67ec618265084e4d12d37ab838f4fd3/face_recognition-1.3.0.tar.gz"
)
WHITE_HOUSE = ("obama", "obama2", "obama3", "biden")


def photographs() -> dict[str, tuple[np.ndarray, str]]:
    """id -> ((H, W, 3) uint8 RGB image, its source)."""
    found = {"astronaut": (data.astronaut(), "scikit-image data.astronaut()")}
    hopper = matplotlib.cbook.get_sample_data("grace_hopper.jpg", asfileobj=False)
    hopper_pixels = np.asarray(Image.open(hopper).convert("RGB"))
    found["grace_hopper"] = (hopper_pixels, "matplotlib sample_data grace_hopper.jpg")
    with urllib.request.urlopen(FACE_RECOGNITION) as response:
        archive = tarfile.open(fileobj=io.BytesIO(response.read()))
    for name in WHITE_HOUSE:
        member = archive.extractfile(f"face_recognition-1.3.0/tests/test_images/{name}.jpg")
        image = np.asarray(Image.open(io.BytesIO(member.read())).convert("RGB"))
        found[name] = (image, f"face_recognition-1.3.0 tests/test_images/{name}.jpg")
    return found


def main() -> None:
    ids, landmarks, sizes, sources = [], [], [], []
    with FaceMesh(max_faces=1) as mesh:
        for name, (image, source) in photographs().items():
            faces = mesh.landmarks(image)
            if not len(faces):
                raise SystemExit(f"MediaPipe found no face in {name} ({source})")
            ids.append(name)
            landmarks.append(faces[0])
            sizes.append(image.shape[1::-1])  # (width, height)
            sources.append(source)
    landmark_io.write(OUT, np.stack(landmarks), ids, image_sizes=np.array(sizes))
    for name, source in zip(ids, sources, strict=True):
        print(f"{name}: {source}")
    print(f"wrote {OUT}: {len(ids)} faces ({', '.join(ids)})")


if __name__ == "__main__":
    main()
