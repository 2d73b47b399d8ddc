"""`viewfinder query PHOTO --draw OUT.png`: the picture of the query and its top hit
(`viewfinder.service.search.match_drawing`), with the images it needs read here: the query
photo, and the hit from its source file when that is still readable, or else from the
thumbnail the index stores of it."""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import typer
from PIL import Image, ImageOps

from viewfinder.service.search.index_location import AnyIndex
from viewfinder.service.search.match_drawing import draw_matches
from viewfinder.service.search.query import Hit, SearchResult

#: Picture formats `--draw` writes, by the suffix of its path.
DRAWING_SUFFIXES = (".png", ".jpg", ".jpeg")


def drawing_path(value: Path | None) -> Path | None:
    """The `--draw` path, checked: a picture format `write_drawing` writes."""
    if value is not None and value.suffix.lower() not in DRAWING_SUFFIXES:
        raise typer.BadParameter(f"the picture's name must end in {', '.join(DRAWING_SUFFIXES)}")
    return value


def oriented_bgr(data: bytes) -> np.ndarray:
    """An image's bytes as `(H, W, 3) uint8` BGR as a person sees it (EXIF orientation
    applied, as the index's decoding does). Raises `OSError` or `ValueError` when they do
    not decode."""
    with Image.open(io.BytesIO(data)) as opened:
        rgb = np.asarray(ImageOps.exif_transpose(opened).convert("RGB"))
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)


@dataclass(frozen=True)
class HitPicture:
    """The hit's image as drawn, and what it came from, as `write_drawing` says it."""

    image: np.ndarray  # (h, w, 3) uint8 BGR
    source: str


def hit_picture(index: AnyIndex, hit: Hit) -> HitPicture:
    """The hit's image: its source file when it is readable and still of the size indexed,
    else its stored thumbnail (the drawing scales it up to the stored size), else blank."""
    record = index.get(hit.image_id)
    path = record.source_path if record is not None else None
    problem = "no source file recorded"
    if path:
        try:
            image = oriented_bgr(Path(path).read_bytes())
            if (image.shape[1], image.shape[0]) == (hit.width, hit.height):
                return HitPicture(image, f"source file {path}")
            problem = f"source file {path} is not {hit.width}×{hit.height} px any more"
        except (OSError, ValueError) as exc:  # Pillow's "not an image" is an OSError too
            why = exc.strerror if isinstance(exc, OSError) and exc.strerror else "not an image"
            problem = f"source file {path} unreadable: {why}"
    thumbnail = index.thumbnail(hit.image_id)
    if thumbnail:
        try:
            image = oriented_bgr(thumbnail)
            side = max(image.shape[:2])
            return HitPicture(image, f"the stored thumbnail ({side} px; {problem})")
        except (OSError, ValueError):
            pass
    blank = np.full((1, 1, 3), 200, np.uint8)
    return HitPicture(blank, f"nothing: no readable source file or thumbnail ({problem})")


def write_drawing(index: AnyIndex, photo: Path, result: SearchResult, out: Path) -> str:
    """Draw `photo` and the top verified hit of its `result` (the first hit when none is
    verified: no lines then) into `out` (PNG or JPEG by its suffix); the line that says
    what was drawn, and from what. Raises `OSError` when `out` cannot be written and
    `ValueError` when there is no hit."""
    if not result.hits:
        raise ValueError("no hits to draw")
    verified = [h for h in result.hits if h.verified]
    hit = verified[0] if verified else result.hits[0]
    query = oriented_bgr(photo.read_bytes())
    picture = hit_picture(index, hit)
    drawing = draw_matches(
        query,
        (result.query_width, result.query_height),
        picture.image,
        (hit.width, hit.height),
        hit.matches,
        hit.polygon,
    )
    ok, encoded = cv2.imencode(out.suffix.lower(), drawing)
    if not ok:
        raise ValueError(f"cannot encode a picture as {out.suffix}")
    out.write_bytes(encoded.tobytes())
    if verified:
        num = 0 if hit.matches is None else len(hit.matches)
        what = f"{hit.image_id}, {num} of its {hit.num_inliers} inliers and its outline"
    else:
        what = f"{hit.image_id} (first hit): no verified hit, so no matches or outline"
    height, width = drawing.shape[:2]
    return (
        f"drew {out} ({width}×{height} px): the query and {what}; "
        f"the hit drawn from {picture.source}"
    )
