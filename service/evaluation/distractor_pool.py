"""The descriptor pool of the synthetic distractors (`distractors.DistractorPool`): real
RootSIFT rows extracted, with the index's own settings, from photographs that are not in the
benchmarks, by default seeded random views (homography, crop, scale) of the bundled
scikit-image photos (`demo_pool`), or every photo of a user's folder (`folder_pool`).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np

from viewfinder.indexer.build import extract_many
from viewfinder.indexer.features import Features
from viewfinder.indexer.image_files import find_images
from viewfinder.indexer.indexing import IndexingOptions
from viewfinder.indexer.thumbnail import make_thumbnail
from viewfinder.service.evaluation.demo_collection import (
    DEMO_PHOTOS,
    DemoCollectionOptions,
    load_photo,
    random_homography,
)
from viewfinder.service.evaluation.distractors import DistractorOptions, DistractorPool

#: Value of the `distractor_source` setting for the bundled scikit-image photos.
DEMO_SOURCE = "scikit-image demo photos"
#: Rows of a pool's noise bank.
NOISE_ROWS = 1 << 16


def demo_pool_views(
    num_views: int,
    seed: int,
    options: DistractorOptions = DistractorOptions(),
    photos: Sequence[str] = DEMO_PHOTOS,
) -> Iterator[np.ndarray]:
    """`num_views` seeded views `(H, W, 3) uint8` BGR of the scikit-image photos: each a
    random crop, shrunk to a random size and warped by `random_homography`."""
    rng = np.random.default_rng([seed, 1])
    warp = DemoCollectionOptions(max_rotation=35.0, scale_range=(0.6, 1.2), max_perspective=6e-4)
    loaded: dict[str, np.ndarray] = {}
    for v in range(num_views):
        name = photos[v % len(photos)]
        if name not in loaded:
            loaded[name] = load_photo(name)
        photo = loaded[name]
        h, w = photo.shape[:2]
        cw, ch = (max(16, int(round(s * rng.uniform(options.pool_crop, 1.0)))) for s in (w, h))
        x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
        view = photo[y0 : y0 + ch, x0 : x0 + cw]
        side = rng.uniform(*options.pool_max_side)
        factor = side / max(cw, ch)
        view = cv2.resize(
            view,
            (max(16, round(cw * factor)), max(16, round(ch * factor))),
            interpolation=cv2.INTER_AREA if factor < 1 else cv2.INTER_LINEAR,
        )
        hom, size = random_homography(view.shape[1], view.shape[0], warp, rng)
        fill = tuple(int(c) for c in rng.integers(0, 256, 3))
        yield cv2.warpPerspective(
            view,
            hom,
            size,
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=fill,
        )


def _preview(data: bytes, side: int) -> np.ndarray | None:
    """A BGR preview `(h, w, 3) uint8` of image bytes, at most `side` px (the index's
    thumbnail), or None when no thumbnail can be made of them."""
    jpeg = make_thumbnail(data, side)
    if jpeg is None:
        return None
    return cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)


def _pool_from(
    features: Sequence[Features], previews: Sequence[np.ndarray | None], source: str, seed: int
) -> DistractorPool:
    """The pool of the photos of `features` with at least one feature, their `previews`
    and a noise bank seeded with `seed`; ValueError when no photo has a feature."""
    kept = [(f, p) for f, p in zip(features, previews, strict=True) if f.num_features > 0]
    if not kept:
        raise ValueError(f"the distractor pool ({source}) has no features")
    thumbs = tuple(p for _, p in kept if p is not None) or (np.full((192, 256, 3), 128, np.uint8),)
    return DistractorPool(
        np.ascontiguousarray(np.concatenate([f.descriptors for f, _ in kept]), np.float32),
        np.array([f.num_features for f, _ in kept], np.int64),
        thumbs,
        source,
        np.random.default_rng([seed, 3]).standard_normal((NOISE_ROWS, 128), dtype=np.float32),
    )


def demo_pool(
    seed: int,
    indexing: IndexingOptions,
    folder: Path,
    options: DistractorOptions = DistractorOptions(),
    workers: int = 0,
    progress: bool = False,
) -> DistractorPool:
    """The pool of the seeded demo-photo views, written as JPEGs under `folder` and
    extracted with `indexing` (the index's settings) in parallel."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for v, view in enumerate(demo_pool_views(options.pool_views, seed, options)):
        path = folder / f"view{v:04d}.jpg"
        ok, data = cv2.imencode(".jpg", view, [cv2.IMWRITE_JPEG_QUALITY, 92])
        if not ok:
            raise OSError(f"cannot encode {path}")
        path.write_bytes(data.tobytes())
        paths.append(path)
    return _pool_from_files(paths, indexing, workers, progress, DEMO_SOURCE, seed)


def folder_pool(
    folder: Path,
    indexing: IndexingOptions,
    seed: int = 0,
    workers: int = 0,
    progress: bool = False,
    exclude: frozenset[Path] = frozenset(),
) -> DistractorPool:
    """The pool of every image under `folder` (a user's unrelated photos). Raises
    ValueError when one of them is a benchmark image (`exclude`, resolved paths)."""
    paths = [p for _, p in find_images(folder)]
    if not paths:
        raise ValueError(f"no images under {folder}")
    shared = [p for p in paths if p.resolve() in exclude]
    if shared:
        raise ValueError(f"--distractor-images must not hold benchmark images ({shared[0]} is one)")
    return _pool_from_files(paths, indexing, workers, progress, str(Path(folder).resolve()), seed)


def _pool_from_files(
    paths: Sequence[Path],
    indexing: IndexingOptions,
    workers: int,
    progress: bool,
    source: str,
    seed: int,
) -> DistractorPool:
    """The pool of the photos at `paths`, extracted with `indexing` by `workers` processes;
    an unreadable photo is left out."""
    features, previews = [], []
    extracted = extract_many(paths, indexing, workers, progress, desc="distractor pool")
    for path, (result, _) in zip(paths, extracted, strict=True):
        if isinstance(result, str):
            continue  # an unreadable photo is simply not in the pool
        features.append(result)
        previews.append(_preview(path.read_bytes(), indexing.thumbnail_side))
    return _pool_from(features, previews, source, seed)
