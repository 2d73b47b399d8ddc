"""The image catalogue: records of indexed images (no pixels, no features)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Any

from sqlalchemy import Row

#: Longest image id the catalogue holds, characters (`schema.images.image_id`).
MAX_IMAGE_ID_LENGTH = 1024


def is_storable_text(value: str) -> bool:
    """Whether every backend stores and compares `value` as it is: no NUL character
    (PostgreSQL's text types refuse one) and no lone surrogate (no driver can encode one in
    UTF-8; Python decodes undecodable file names to them)."""
    if "\x00" in value:
        return False
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def is_storable_image_id(image_id: str) -> bool:
    """Whether `image_id` can name an image: storable text of 1 … `MAX_IMAGE_ID_LENGTH`
    characters. No stored image has any other id, so a lookup of one finds nothing."""
    return 0 < len(image_id) <= MAX_IMAGE_ID_LENGTH and is_storable_text(image_id)


def check_storable(image: "NewImage") -> None:
    """Raise `ValueError` unless every backend can store `image`'s record as it is: its id
    (`is_storable_image_id`), its source path (storable text) and its metadata (a JSON
    object without NaN or infinities, which JSON has no token for: PostgreSQL refuses
    them, and no HTTP response could carry them)."""
    if not is_storable_image_id(image.image_id):
        raise ValueError(f"image id {image.image_id!r} cannot be stored: it must be 1–{MAX_IMAGE_ID_LENGTH} "
                         "characters of valid Unicode without NUL")
    if image.source_path is not None and not is_storable_text(image.source_path):
        raise ValueError(f"source path {image.source_path!r} of {image.image_id!r} cannot be stored: "
                         "it must be valid Unicode without NUL")
    if not isinstance(image.metadata or {}, dict):
        raise ValueError(f"metadata of {image.image_id!r} must be a JSON object")
    try:
        json.dumps(image.metadata or {}, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"metadata of {image.image_id!r} is not storable JSON: {exc}") from exc


def utc(moment: datetime) -> datetime:
    """A stored time as an aware UTC datetime, whatever the backend gives back: SQLite
    drops the zone (times are written in UTC), PostgreSQL answers in the session's zone."""
    return moment.replace(tzinfo=timezone.utc) if moment.tzinfo is None else moment.astimezone(timezone.utc)


@dataclass(frozen=True)
class ImageRecord:
    """One indexed image as stored; `image_id` is the caller's name for it."""

    image_id: str
    width: int  # px
    height: int  # px
    num_features: int
    added_at: datetime  # aware, UTC
    source_path: str | None = None
    metadata: dict[str, Any] = field(default_factory=dict)
    pk: int = 0  # internal row id, used by postings

    @classmethod
    def from_row(cls, row: Row) -> "ImageRecord":
        m = row._mapping
        return cls(image_id=m["image_id"], width=m["width"], height=m["height"],
                   num_features=m["num_features"], added_at=utc(m["added_at"]),
                   source_path=m["source_path"], metadata=dict(m["metadata"] or {}), pk=m["pk"])


@dataclass(frozen=True)
class NewImage:
    """An image ready to be written: its record fields plus features quantised to words.

    `keypoints` is `(N, 4) float32` (x, y, scale, angle); `words` is `(N,) int32`;
    `codes`, when the index keeps descriptor codes, is `(N, width) int8` (bytes per feature); `signatures`,
    when its vocabulary has a Hamming embedding, `(N,) uint64`, both in keypoint order.
    """

    image_id: str
    width: int
    height: int
    keypoints: Any
    words: Any
    source_path: str | None = None
    metadata: dict[str, Any] = field(default_factory=dict)
    thumbnail_jpeg: bytes | None = None
    codes: Any = None
    signatures: Any = None
