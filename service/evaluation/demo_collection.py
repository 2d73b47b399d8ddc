"""A small demo collection made on the spot from the photographs scikit-image ships.

`make_demo_collection` writes each photo as a JPEG under `<folder>/images/` (the part to
index) and, under `<folder>/queries/` (not to be indexed), a copy of each photo warped by
a known, seeded homography, with `queries/truth.json` recording which image every query
shows and the homography `query_from_db` (`(3, 3)`, database pixels → query pixels,
coordinates `(x, y)` as in OpenCV). The photos are part of the scikit-image package, so
nothing is downloaded.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

#: `skimage.data` functions whose photographs are installed with scikit-image (no download)
#: and carry enough texture for local features.
DEMO_PHOTOS = (
    "astronaut",
    "brick",
    "camera",
    "cell",
    "chelsea",
    "clock",
    "coffee",
    "coins",
    "gravel",
    "hubble_deep_field",
    "immunohistochemistry",
    "moon",
    "page",
    "retina",
    "rocket",
    "text",
)

#: Folder names inside a demo collection.
IMAGES_DIR = "images"
QUERIES_DIR = "queries"
TRUTH_FILE = "truth.json"


@dataclass(frozen=True)
class DemoCollectionOptions:
    """What the demo collection holds and how its queries are warped."""

    photos: tuple[str, ...] = DEMO_PHOTOS  # skimage.data function names
    max_side: int = 800  # longest side of a collection image, px (larger photos are shrunk)
    jpeg_quality: int = 92  # JPEG quality of the saved images, 1–100
    max_rotation: float = 25.0  # largest in-plane rotation of a query, degrees
    scale_range: tuple[float, float] = (0.75, 1.1)  # query scale relative to the original, ratio
    max_perspective: float = 3e-4  # largest projective term of the homography, 1/px
    seed: int = 0  # seeds the warps


@dataclass(frozen=True)
class DemoQuery:
    """One warped copy: `path` shows `image_id` with `query_from_db` `(3, 3) float64`."""

    path: Path
    image_id: str
    query_from_db: np.ndarray


@dataclass(frozen=True)
class DemoCollection:
    """Where the collection was written and what its queries show."""

    root: Path
    images_dir: Path
    queries_dir: Path
    queries: tuple[DemoQuery, ...]


def load_photo(name: str) -> np.ndarray:
    """The `skimage.data` photo `name` as `(H, W, 3) uint8` BGR (OpenCV's channel order)."""
    import skimage.data

    image = np.asarray(getattr(skimage.data, name)())
    if image.dtype == bool:
        image = image.astype(np.uint8) * 255
    elif image.dtype != np.uint8:
        image = np.clip(image * (255.0 / max(float(image.max()), 1e-9)), 0, 255).astype(np.uint8)
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if image.shape[2] == 4:
        image = image[:, :, :3]
    return cv2.cvtColor(image, cv2.COLOR_RGB2BGR)


def random_homography(
    width: int, height: int, options: DemoCollectionOptions, rng: np.random.Generator
) -> tuple[np.ndarray, tuple[int, int]]:
    """A seeded rotation, scale and perspective about the image centre, translated so the
    whole warped image fits in the returned `(width, height)` canvas (px)."""
    angle = np.radians(rng.uniform(-options.max_rotation, options.max_rotation))
    scale = rng.uniform(*options.scale_range)
    c, s = np.cos(angle), np.sin(angle)
    centre = np.array([[1, 0, -width / 2], [0, 1, -height / 2], [0, 0, 1]], np.float64)
    similarity = np.array([[scale * c, -scale * s, 0], [scale * s, scale * c, 0], [0, 0, 1]])
    perspective = np.eye(3)
    perspective[2, :2] = rng.uniform(-options.max_perspective, options.max_perspective, 2)
    h = perspective @ similarity @ centre
    corners = np.array([[0, 0, 1], [width, 0, 1], [width, height, 1], [0, height, 1]], np.float64)
    mapped = corners @ h.T
    mapped = mapped[:, :2] / mapped[:, 2:]
    low, high = mapped.min(axis=0), mapped.max(axis=0)
    h = np.array([[1, 0, -low[0]], [0, 1, -low[1]], [0, 0, 1]]) @ h
    h /= h[2, 2]
    size = np.ceil(high - low).astype(int)
    return h, (int(size[0]), int(size[1]))


def _shrink(image: np.ndarray, max_side: int) -> np.ndarray:
    longest = max(image.shape[:2])
    if not max_side or longest <= max_side:
        return image
    factor = max_side / longest
    size = (round(image.shape[1] * factor), round(image.shape[0] * factor))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def _write_jpeg(path: Path, image: np.ndarray, quality: int) -> None:
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise OSError(f"cannot encode {path}")
    path.write_bytes(data.tobytes())


def make_demo_collection(
    folder: Path, options: DemoCollectionOptions = DemoCollectionOptions()
) -> DemoCollection:
    """Write the collection and its warped queries under `folder` (created if missing).

    Re-running rewrites the same files (the warps are seeded). Image ids, as `build_folder`
    names them when indexing `<folder>/images`, are `<photo>.jpg`.
    """
    root = Path(folder)
    images_dir, queries_dir = root / IMAGES_DIR, root / QUERIES_DIR
    images_dir.mkdir(parents=True, exist_ok=True)
    queries_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(options.seed)
    queries = []
    for name in options.photos:
        image = _shrink(load_photo(name), options.max_side)
        height, width = image.shape[:2]
        image_id = f"{name}.jpg"
        _write_jpeg(images_dir / image_id, image, options.jpeg_quality)
        h, size = random_homography(width, height, options, rng)
        warped = cv2.warpPerspective(
            image,
            h,
            size,
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=(255, 255, 255),
        )
        query_path = queries_dir / image_id
        _write_jpeg(query_path, warped, options.jpeg_quality)
        queries.append(DemoQuery(query_path, image_id, h))
    truth = [
        {"query": q.path.name, "image_id": q.image_id, "query_from_db": q.query_from_db.tolist()}
        for q in queries
    ]
    (queries_dir / TRUTH_FILE).write_text(json.dumps(truth, indent=1))
    return DemoCollection(root, images_dir, queries_dir, tuple(queries))
