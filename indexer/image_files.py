"""Image files and cached features on disk: finding a folder's images, reading a file,
and the `.npz` cache of extracted features that builds and evaluations share.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from viewfinder.indexer.features import Features

#: File name endings treated as images (case-insensitive).
IMAGE_SUFFIXES = frozenset(
    {
        ".jpg",
        ".jpeg",
        ".png",
        ".webp",
        ".tif",
        ".tiff",
        ".bmp",
        ".ppm",
        ".pgm",
        ".pbm",
        ".pnm",
        ".gif",
    }
)


def find_images(root: Path) -> list[tuple[str, Path]]:
    """`(image_id, path)` for every image file under `root`, sorted by id."""
    root = Path(root)
    if not root.is_dir():
        raise NotADirectoryError(f"{root} is not a folder")
    found = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for name in filenames:
            path = Path(dirpath) / name
            if path.suffix.lower() in IMAGE_SUFFIXES and not name.startswith("."):
                found.append((path.relative_to(root).as_posix(), path))
    return sorted(found)


def read_file(path: Path) -> bytes:
    """The bytes of the file at `path`."""
    with open(path, "rb") as f:
        return f.read()


def save_features(path: Path, features: Features, **extra: float) -> None:
    """Write `features` (and scalar `extra` values) to an `.npz` file; their grey image,
    when they keep one, as lossless PNG bytes."""
    path.parent.mkdir(parents=True, exist_ok=True)
    grey = {}
    if features.grey is not None:
        ok, png = cv2.imencode(".png", features.grey)
        if not ok:
            raise ValueError(f"cannot encode the grey image of {path}")
        grey = {"grey_png": png.ravel()}
    np.savez(
        path,
        keypoints=features.keypoints,
        descriptors=features.descriptors,
        size=np.array([features.width, features.height]),
        scale=np.array([features.scale]),
        **grey,
        **{k: np.array([v]) for k, v in extra.items()},
    )


def load_features(path: Path) -> tuple[Features, dict[str, float]]:
    """What `save_features` wrote: the features and the `extra` values."""
    stored = ("keypoints", "descriptors", "size", "scale", "grey_png")
    with np.load(path) as z:
        extra = {k: float(z[k][0]) for k in z.files if k not in stored}
        scale = float(z["scale"][0]) if "scale" in z.files else 1.0
        grey = None
        if "grey_png" in z.files:
            grey = cv2.imdecode(z["grey_png"], cv2.IMREAD_GRAYSCALE)
        return Features(
            z["keypoints"], z["descriptors"], int(z["size"][0]), int(z["size"][1]), scale, grey
        ), extra
