"""Real photographs as distractors for `viewfinder bench scale --as-photos`: the photos of a
folder indexed as themselves, and, past the folder's size, seeded perturbed views of them,
each written as a JPEG file and extracted for real by the normal build.

A view of a photo takes, in order: a crop keeping 70–100 % of the area (aspect kept), a
random homography moving each corner by up to 15 % of the side, a rescale of 0.6–1.0,
brightness and contrast within ±20 %, and JPEG re-encoding at quality 60–90 (the ranges of
`ViewOptions`). Views of one photo share its content but not its pixels, its keypoints or
its words: what a collection holding near-duplicates of the same object looks like.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from viewfinder.indexer.image_files import find_images

#: Prefix of the ids of distractor photos and views.
DISTRACTOR_PREFIX = "distractor/"


@dataclass(frozen=True)
class ViewOptions:
    """Ranges of the perturbations of a view (each drawn uniformly)."""

    min_area: float = 0.70  # share of the photo's area the crop keeps, at least
    corner_shift: float = 0.15  # a corner moves by up to this share of the side, each axis
    min_scale: float = 0.6  # the view is the crop rescaled by 0.6–1.0
    max_scale: float = 1.0
    photometric: float = 0.20  # brightness and contrast within ±20 %
    min_quality: int = 60  # JPEG quality 60–90
    max_quality: int = 90

    def __post_init__(self) -> None:
        if not 0 < self.min_area <= 1 or not 0 <= self.corner_shift < 0.5:
            raise ValueError("min_area must be in (0, 1] and corner_shift in [0, 0.5)")
        if not 0 < self.min_scale <= self.max_scale:
            raise ValueError("need 0 < min_scale <= max_scale")
        if not 1 <= self.min_quality <= self.max_quality <= 100:
            raise ValueError("need 1 <= min_quality <= max_quality <= 100")


def photo_id(relative: str) -> str:
    """The id of the distractor photo at `relative` (a POSIX path under the folder)."""
    return f"{DISTRACTOR_PREFIX}{relative}"


def view_id(seed: int, i: int) -> str:
    """The id of the `i`-th view of a run seeded `seed`."""
    return f"{DISTRACTOR_PREFIX}view-{seed}/{i:07d}.jpg"


def shifted_corners(
    width: float, height: float, corner_shift: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """The corners `(4, 2) float32` of a `width` × `height` px image, `(0, 0)`, `(w, 0)`,
    `(w, h)`, `(0, h)`, and the same corners each moved by a uniform draw of up to
    `corner_shift` × the side along each axis: `cv2.getPerspectiveTransform(corners, moved)`
    is the homography of a view."""
    corners = np.array([[0, 0], [width, 0], [width, height], [0, height]], np.float32)
    shift = rng.uniform(-corner_shift, corner_shift, (4, 2)) * [width, height]
    return corners, corners + shift.astype(np.float32)


def brightness_contrast(image: np.ndarray, amount: float, rng: np.random.Generator) -> np.ndarray:
    """`image` (uint8) with its contrast scaled by `1 + u` and `255 v` grey levels added, `u`
    then `v` drawn uniformly within `±amount`, saturated to uint8."""
    contrast = 1.0 + rng.uniform(-amount, amount)
    brightness = 255.0 * rng.uniform(-amount, amount)
    return cv2.convertScaleAbs(image, alpha=contrast, beta=brightness)


def perturbed_view(image: np.ndarray, rng: np.random.Generator, options: ViewOptions) -> bytes:
    """A seeded perturbed view of `image` `(H, W, 3) uint8` (BGR), as JPEG bytes (see the
    module docstring for the perturbations)."""
    height, width = image.shape[:2]
    area = rng.uniform(options.min_area, 1.0)
    side = np.sqrt(area)
    crop_w, crop_h = max(int(round(width * side)), 8), max(int(round(height * side)), 8)
    x0 = int(rng.integers(0, width - crop_w + 1))
    y0 = int(rng.integers(0, height - crop_h + 1))
    crop = image[y0 : y0 + crop_h, x0 : x0 + crop_w]
    scale = rng.uniform(options.min_scale, options.max_scale)
    corners, moved = shifted_corners(crop_w, crop_h, options.corner_shift, rng)
    target = moved * np.float32(scale)
    target -= target.min(axis=0)
    homography = cv2.getPerspectiveTransform(corners, target.astype(np.float32))
    out_w = max(int(np.ceil(target[:, 0].max())), 8)
    out_h = max(int(np.ceil(target[:, 1].max())), 8)
    warped = cv2.warpPerspective(
        crop, homography, (out_w, out_h), flags=cv2.INTER_AREA, borderMode=cv2.BORDER_REFLECT
    )
    adjusted = brightness_contrast(warped, options.photometric, rng)
    quality = int(rng.integers(options.min_quality, options.max_quality + 1))
    ok, encoded = cv2.imencode(".jpg", adjusted, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return encoded.tobytes()


def view_seed(seed: int, i: int) -> int:
    """The seed of view `i` of a run seeded `seed`: views are independent of the order and
    the number of processes that make them."""
    digest = hashlib.blake2b(f"{seed}:{i}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little")


def write_views(
    photos: Sequence[Path],
    count: int,
    folder: Path,
    seed: int,
    options: ViewOptions = ViewOptions(),
    progress: bool = False,
) -> Iterator[tuple[str, Path]]:
    """Write `count` views of `photos` under `folder` (view `i` of photo `i mod len`), each
    once: a view already on disk is kept. Yields `(view id, path)`; photos that cannot be
    decoded are skipped, as the build skips them."""
    if count and not photos:
        raise ValueError("no photos to make views of")
    folder.mkdir(parents=True, exist_ok=True)
    for i in tqdm(range(count), desc="distractor views", unit="img", disable=not progress):
        path = folder / f"{i:07d}.jpg"
        if not path.exists():
            image = cv2.imread(str(photos[i % len(photos)]), cv2.IMREAD_COLOR)
            if image is None:
                continue
            data = perturbed_view(image, np.random.default_rng(view_seed(seed, i)), options)
            partial = path.with_suffix(".part")
            partial.write_bytes(data)
            partial.replace(path)
        yield view_id(seed, i), path


@dataclass(frozen=True)
class PhotoDistractors:
    """The distractor files of a run: `photos` and `views`, each `(id, path)`."""

    photos: list[tuple[str, Path]]
    views: list[tuple[str, Path]]

    @property
    def files(self) -> list[tuple[str, Path]]:
        return self.photos + self.views


def photo_distractors(
    folder: Path,
    count: int,
    seed: int,
    views_folder: Path,
    exclude: frozenset[Path] = frozenset(),
    progress: bool = False,
) -> PhotoDistractors:
    """The `count` distractors of `folder`'s photos (every photo when `count` is 0): a
    seeded sample of them when `count` is below their number, else all of them plus
    `count − len(photos)` views written under `views_folder` (`write_views`). Files in
    `exclude` (resolved paths: the benchmarks' own images) are never distractors."""
    found = [
        (photo_id(relative), path)
        for relative, path in find_images(folder)
        if path.resolve() not in exclude
    ]
    if not found:
        raise ValueError(f"no photos under {folder}")
    if count and count < len(found):
        chosen = np.sort(np.random.default_rng(seed).choice(len(found), count, replace=False))
        return PhotoDistractors([found[i] for i in chosen], [])
    extra = max(count - len(found), 0)
    views = list(
        write_views([p for _, p in found], extra, views_folder, seed, ViewOptions(), progress)
    )
    return PhotoDistractors(found, views)
