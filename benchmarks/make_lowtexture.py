#!/usr/bin/env python3
"""Generate the low-texture benchmark: flat drawn objects on cluttered photos.

Usage:
    python benchmarks/make_lowtexture.py OUT [--seed 0] [--objects 100] [--queries-per-object 3]
                                         [--distractors 1000] [--backgrounds DIR]

Writes under OUT a benchmark that `viewfinder eval OUT` scores (`benchmark.json`, the format
of `viewfinder.service.evaluation.benchmark`):

- `objects/NNN.png`: the database objects, each one of four kinds drawn in flat colours on a
  white or plain background, 400–640 px a side: a logo (2–3 filled polygons, discs, ellipses
  or thick arcs), line art (2–4 strokes and outlines), a silhouette (one filled irregular
  shape) or a sign (2–4 glyphs of `cv2.putText` on a plate);
- `distractor/NNN.png`: more objects of the same generator, in the database, relevant to
  no query;
- `queries/NNN-K.jpg`: view K of object NNN, 640 × 480 or 480 × 640 px: the object's drawn
  pixels (not its background) warped by a homography that moves each corner by up to 20 % of
  the side, scaled to 0.4–1.0 of the frame, pasted on a random crop of a photo (by default
  the scikit-image photos of `DEMO_PHOTOS`, shipped with the package), then blurred (Gaussian,
  σ up to 2 px), brightness and contrast changed within ±30 % and noise added (σ up to 5 grey
  levels); JPEG quality 90.

`homographies` holds every query's true `query_from_db` (`src` the object, `dst` the query;
`x_dst ~ H @ x_src`, pixels `(x, y)`), and `kinds` (ignored by the loader) each database
image's kind. Object `i` is drawn from `default_rng([seed, 0, i])`, distractor `j` from
`[seed, 1, j]`, view `k` of object `i` from `[seed, 2, i, k]`: the same seed writes the same
bytes, and a smaller benchmark holds the first objects of a larger one.
"""

from __future__ import annotations

import argparse
import functools
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import cv2
import numpy as np

from viewfinder.indexer.image_files import find_images
from viewfinder.service.evaluation.benchmark import BENCHMARK_FILENAME
from viewfinder.service.evaluation.demo_collection import DEMO_PHOTOS, load_photo
from viewfinder.service.evaluation.real_distractors import brightness_contrast, shifted_corners

T = TypeVar("T")


def _bgr(hex_colours: str) -> tuple[tuple[int, int, int], ...]:
    """`"rrggbb …"` as OpenCV's BGR triples."""
    return tuple((int(h[4:], 16), int(h[2:4], 16), int(h[:2], 16)) for h in hex_colours.split())


#: Flat fill colours.
PALETTE = _bgr("c82828 f09628 e6c81e 28a03c 146e96 283cc8 82288c 323c5a 1e1e1e")
#: Plain backgrounds of the database images (white the most often).
BACKGROUNDS = _bgr("ffffff ffffff faf5f0 ebf0eb")
GLYPHS = "ABCDEFGHJKLMNPRSTUVWXYZ23456789"
FONTS = (cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_TRIPLEX)


@dataclass(frozen=True)
class QueryOptions:
    """How a query view of an object is made (each value drawn uniformly in its range)."""

    frame: tuple[int, int] = (640, 480)  # query (width, height) px, or its transpose
    corner_shift: float = 0.20  # each corner moves by up to this share of the side, each axis
    scale: tuple[float, float] = (0.4, 1.0)  # object's extent over the frame's, ratio
    max_blur: float = 2.0  # Gaussian blur σ, px
    max_noise: float = 5.0  # additive Gaussian noise σ, grey levels
    photometric: float = 0.30  # brightness and contrast within ±30 %
    min_crop: float = 0.5  # a background crop keeps at least this share of the photo's side
    jpeg_quality: int = 90  # of the saved query, 1–100


@dataclass
class Drawing:
    """An object being drawn: `image` `(H, W, 3) uint8` BGR and `mask` `(H, W) uint8`, 255
    where something was drawn, on a plain `background` (BGR)."""

    image: np.ndarray
    mask: np.ndarray
    background: tuple[int, int, int]

    @classmethod
    def blank(cls, width: int, height: int, background: tuple[int, int, int]) -> Drawing:
        return cls(
            np.full((height, width, 3), background, np.uint8),
            np.zeros((height, width), np.uint8),
            background,
        )

    @property
    def size(self) -> np.ndarray:
        """`(width, height)` px, float64."""
        return np.array(self.mask.shape[::-1], np.float64)

    @property
    def side(self) -> int:
        return min(self.mask.shape)

    def paint(self, colour: tuple[int, ...], draw: Callable[..., Any], *args, **kwargs) -> None:
        """`draw(target, *args, color=…, lineType=LINE_AA, **kwargs)` (an OpenCV drawing
        function) on the image in `colour` and on the mask in 255."""
        kwargs.setdefault("lineType", cv2.LINE_AA)
        draw(self.image, *args, color=tuple(int(c) for c in colour), **kwargs)
        draw(self.mask, *args, color=(255,), **kwargs)

    def framed(self, longest: int, margin: float) -> Drawing:
        """What was drawn, cropped with a margin of `margin` × its longer side and resized
        to a longer side of `longest` px."""
        x, y, w, h = cv2.boundingRect(self.mask)
        pad = round(margin * max(w, h))
        factor = longest / (max(w, h) + 2 * pad)
        size = (round((w + 2 * pad) * factor), round((h + 2 * pad) * factor))

        def fit(layer: np.ndarray, fill: tuple[int, ...] | int) -> np.ndarray:
            crop = layer[y : y + h, x : x + w]
            bordered = cv2.copyMakeBorder(crop, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=fill)
            return cv2.resize(bordered, size, interpolation=cv2.INTER_AREA)

        return Drawing(fit(self.image, self.background), fit(self.mask, 0), self.background)


def radial_outline(
    rng: np.random.Generator, centre: np.ndarray, radius: float, vertices: int, wobble: float
) -> np.ndarray:
    """A closed outline `(vertices, 1, 2) int32` around `centre` (x, y px): evenly spaced
    angles, radius `radius` px times a smooth random factor of `1 ± wobble` (four random
    harmonics) when `vertices` is large, or a random factor in `[1 − wobble, 1]` per vertex
    (a polygon) when it is small."""
    angles = np.linspace(0, 2 * np.pi, vertices, endpoint=False) + rng.uniform(0, 2 * np.pi)
    if vertices > 12:
        k = np.arange(2, 6)
        amplitude = rng.uniform(0, wobble, k.size) / np.sqrt(k - 1)
        phase = rng.uniform(0, 2 * np.pi, k.size)
        factor = 1 + (amplitude * np.cos(np.outer(angles, k) + phase)).sum(axis=1)
    else:
        factor = rng.uniform(1 - wobble, 1, vertices)
    r = radius * np.maximum(factor, 0.25)
    points = centre + np.stack([r * np.cos(angles), r * np.sin(angles)], axis=1)
    return np.round(points).astype(np.int32).reshape(-1, 1, 2)


def _pick(rng: np.random.Generator, items: Sequence[T]) -> T:
    return items[int(rng.integers(len(items)))]


def _luma(colour: tuple[int, int, int]) -> float:
    return 0.114 * colour[0] + 0.587 * colour[1] + 0.299 * colour[2]


def draw_logo(d: Drawing, rng: np.random.Generator) -> None:
    """2–3 filled primitives (polygon, disc, ellipse, thick arc) in palette colours."""
    for _ in range(int(rng.integers(2, 4))):
        centre = rng.uniform(0.3, 0.7, 2) * d.size
        radius = rng.uniform(0.12, 0.28) * d.side
        colour, c = _pick(rng, PALETTE), tuple(int(v) for v in centre)
        shape = int(rng.integers(4))
        if shape == 0:
            outline = radial_outline(rng, centre, radius, int(rng.integers(3, 7)), 0.4)
            d.paint(colour, cv2.fillPoly, [outline])
        elif shape == 1:
            d.paint(colour, cv2.circle, c, int(radius), thickness=-1)
        else:
            axes = (int(radius), int(radius * rng.uniform(0.4, 1.0)))
            angle, start = (float(a) for a in rng.uniform(0, 360, 2))
            span = 360.0 if shape == 2 else float(rng.uniform(90, 270))
            thick = -1 if shape == 2 else max(6, int(rng.uniform(0.04, 0.08) * d.side))
            d.paint(colour, cv2.ellipse, c, axes, angle, start, start + span, thickness=thick)


def draw_line_art(d: Drawing, rng: np.random.Generator) -> None:
    """2–4 strokes of one colour: open polylines, polygon outlines and circles."""
    colour = _pick(rng, PALETTE)
    thick = max(4, int(rng.uniform(0.012, 0.025) * d.side))
    for _ in range(int(rng.integers(2, 5))):
        shape = int(rng.integers(3))
        centre = rng.uniform(0.3, 0.7, 2) * d.size
        radius = rng.uniform(0.12, 0.3) * d.side
        if shape == 0:
            points = np.round(rng.uniform(0.1, 0.9, (int(rng.integers(3, 6)), 2)) * d.size)
            line = points.astype(np.int32).reshape(-1, 1, 2)
        elif shape == 1:
            line = radial_outline(rng, centre, radius, int(rng.integers(4, 7)), 0.3)
        else:
            line = radial_outline(rng, centre, radius, 90, 0.0)  # a circle
        d.paint(colour, cv2.polylines, [line], shape > 0, thickness=thick)


def draw_silhouette(d: Drawing, rng: np.random.Generator) -> None:
    """One filled irregular shape, smooth, in one colour."""
    centre = d.size * rng.uniform(0.45, 0.55, 2)
    outline = radial_outline(rng, centre, rng.uniform(0.3, 0.4) * d.side, 180, 0.5)
    d.paint(_pick(rng, PALETTE), cv2.fillPoly, [outline])


def draw_sign(d: Drawing, rng: np.random.Generator) -> None:
    """A plate with 2–4 glyphs (`cv2.putText`) centred on it."""
    w, h = (int(s) for s in d.size)
    pw, ph = int(w * rng.uniform(0.7, 0.9)), int(h * rng.uniform(0.35, 0.7))
    x0, y0 = (w - pw) // 2, (h - ph) // 2
    plate = _pick(rng, PALETTE)
    legible = [c for c in PALETTE if abs(_luma(c) - _luma(plate)) > 60]
    ink = _pick(rng, legible)
    d.paint(plate, cv2.rectangle, (x0, y0), (x0 + pw, y0 + ph), thickness=-1)
    text = "".join(rng.choice(list(GLYPHS), int(rng.integers(2, 5))))
    font = _pick(rng, FONTS)
    (tw, th), _ = cv2.getTextSize(text, font, 1.0, 2)
    scale = min(0.8 * pw / tw, 0.6 * ph / th)
    thick = max(2, int(scale * 2.5))
    (tw, th), _ = cv2.getTextSize(text, font, scale, thick)
    origin = (x0 + (pw - tw) // 2, y0 + (ph + th) // 2)
    d.paint(ink, cv2.putText, text, origin, font, scale, thickness=thick)


DRAW = {
    "logo": draw_logo,
    "line-art": draw_line_art,
    "silhouette": draw_silhouette,
    "sign": draw_sign,
}
KINDS = tuple(DRAW)


def draw_object(rng: np.random.Generator) -> tuple[str, Drawing]:
    """A random object: its kind and its drawing, drawn on a canvas 1000 px at its shorter
    side, cropped to what was drawn with a 6 % margin and resized to a longer side of
    400–640 px."""
    background = _pick(rng, BACKGROUNDS)
    size = [1000, int(rng.integers(1000, 1400))]
    canvas = Drawing.blank(*(size if rng.random() < 0.5 else size[::-1]), background)
    kind = _pick(rng, KINDS)
    DRAW[kind](canvas, rng)
    return kind, canvas.framed(int(rng.integers(400, 641)), 0.06)


def background_crop(
    photo: np.ndarray, size: tuple[int, int], rng: np.random.Generator, min_crop: float
) -> np.ndarray:
    """A random crop of `photo` of the aspect of `size` (width, height), resized to it."""
    height, width = photo.shape[:2]
    fit = min(width / size[0], height / size[1]) * rng.uniform(min_crop, 1.0)
    cw, ch = max(1, round(size[0] * fit)), max(1, round(size[1] * fit))
    x0, y0 = int(rng.integers(0, width - cw + 1)), int(rng.integers(0, height - ch + 1))
    return cv2.resize(photo[y0 : y0 + ch, x0 : x0 + cw], size, interpolation=cv2.INTER_AREA)


def make_query(
    drawing: Drawing, background: np.ndarray, rng: np.random.Generator, options: QueryOptions
) -> tuple[np.ndarray, np.ndarray]:
    """The drawn pixels of `drawing` pasted on `background` (already of the frame's size)
    under a random homography, then blurred, brightness/contrast-changed and noised.

    Returns the query `(h, w, 3) uint8` BGR and `query_from_db` `(3, 3) float64`, which maps
    the object's corners inside the frame."""
    qh, qw = background.shape[:2]
    h, w = drawing.mask.shape
    corners, moved = shifted_corners(w, h, options.corner_shift, rng)
    low = moved.min(axis=0)
    extent = moved.max(axis=0) - low
    fill = rng.uniform(*options.scale) * min(qw / extent[0], qh / extent[1])
    offset = rng.uniform(0, 1, 2) * (np.array([qw, qh]) - extent * fill)
    target = ((moved - low) * fill + offset).astype(np.float32)
    H = cv2.getPerspectiveTransform(corners, target)
    warped = cv2.warpPerspective(drawing.image, H, (qw, qh), flags=cv2.INTER_LINEAR)
    alpha = cv2.warpPerspective(drawing.mask, H, (qw, qh), flags=cv2.INTER_LINEAR)
    alpha = (alpha.astype(np.float32) / 255)[:, :, None]
    query = warped * alpha + background * (1 - alpha)
    sigma = rng.uniform(0, options.max_blur)
    if sigma > 0.1:
        query = cv2.GaussianBlur(query, (0, 0), sigma)
    query = brightness_contrast(np.clip(query, 0, 255).astype(np.uint8), options.photometric, rng)
    noise = rng.standard_normal(query.shape, dtype=np.float32) * rng.uniform(0, options.max_noise)
    query = np.clip(query + noise + 0.5, 0, 255).astype(np.uint8)
    return query, H / H[2, 2]


def photo_sources(folder: Path | None) -> list[str | Path]:
    """The background photos: names of scikit-image photos, or the files of `folder`."""
    sources = list(DEMO_PHOTOS) if folder is None else [p for _, p in find_images(folder)]
    if not sources:
        raise ValueError(f"no photos under {folder}")
    return sources


@functools.lru_cache(maxsize=32)
def load_source(source: str | Path) -> np.ndarray:
    """A background photo `(H, W, 3) uint8` BGR."""
    photo = load_photo(source) if isinstance(source, str) else cv2.imread(str(source))
    if photo is None:
        raise ValueError(f"cannot read {source}")
    return photo


def _write(path: Path, image: np.ndarray, params: list[int] | None = None) -> None:
    ok, data = cv2.imencode(path.suffix, image, params or [])
    if not ok:
        raise OSError(f"cannot encode {path}")
    path.write_bytes(data.tobytes())


def make_benchmark(
    out: Path,
    seed: int = 0,
    num_objects: int = 100,
    queries_per_object: int = 3,
    num_distractors: int = 1000,
    backgrounds: Path | None = None,
    options: QueryOptions = QueryOptions(),
) -> Path:
    """Write the benchmark under `out` (see the module docstring); returns its
    `benchmark.json`."""
    for sub in ("objects", "distractor", "queries"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    photos = photo_sources(backgrounds)
    database, kinds, queries, homographies = [], {}, [], []
    for stream, count, folder in ((0, num_objects, "objects"), (1, num_distractors, "distractor")):
        width = max(3, len(str(count - 1)))
        for i in range(count):
            kind, drawing = draw_object(np.random.default_rng([seed, stream, i]))
            name = f"{folder}/{i:0{width}d}.png"
            _write(out / name, drawing.image)
            database.append(name)
            kinds[name] = kind
            for k in range(queries_per_object if stream == 0 else 0):
                rng = np.random.default_rng([seed, 2, i, k])
                frame = options.frame if rng.random() < 0.5 else options.frame[::-1]
                background = background_crop(
                    load_source(_pick(rng, photos)),
                    frame,
                    rng,
                    options.min_crop,
                )
                query, H = make_query(drawing, background, rng, options)
                qname = f"queries/{i:0{width}d}-{k}.jpg"
                _write(out / qname, query, [cv2.IMWRITE_JPEG_QUALITY, options.jpeg_quality])
                queries.append({"image": qname, "relevant": [name], "junk": [], "roi": None})
                homographies.append({"src": name, "dst": qname, "H": H.tolist()})
    source = "scikit-image demo photos" if backgrounds is None else str(backgrounds)
    benchmark = {
        "name": "lowtexture",
        "description": "Flat drawn objects (logos, line art, silhouettes, signs) pasted on "
        f"cluttered photos ({source}); {num_distractors} drawn distractors.",
        "source": f"benchmarks/make_lowtexture.py --seed {seed}",
        "database": database,
        "queries": queries,
        "queries_in_database": False,
        "homographies": homographies,
        "kinds": kinds,
    }
    path = out / BENCHMARK_FILENAME
    path.write_text(json.dumps(benchmark, indent=1) + "\n", encoding="utf-8")
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--seed", metavar="N", type=int, default=0)
    parser.add_argument("--objects", dest="num_objects", metavar="N", type=int, default=100)
    parser.add_argument("--queries-per-object", metavar="N", type=int, default=3)
    parser.add_argument(
        "--distractors", dest="num_distractors", metavar="N", type=int, default=1000
    )
    parser.add_argument(
        "--backgrounds", metavar="DIR", type=Path, help="photo folder (default: scikit-image's)"
    )
    path = make_benchmark(**vars(parser.parse_args(argv)))
    print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
