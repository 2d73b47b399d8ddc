"""The image catalogue: records of indexed images (no pixels, no features)."""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime
from typing import Any

from sqlalchemy import Row


@dataclass(frozen=True)
class ImageRecord:
    """One indexed image as stored; `image_id` is the caller's name for it."""

    image_id: str
    width: int  # px
    height: int  # px
    num_features: int
    added_at: datetime
    source_path: str | None = None
    metadata: dict[str, Any] = field(default_factory=dict)
    pk: int = 0  # internal row id, used by postings

    @classmethod
    def from_row(cls, row: Row) -> "ImageRecord":
        m = row._mapping
        return cls(image_id=m["image_id"], width=m["width"], height=m["height"],
                   num_features=m["num_features"], added_at=m["added_at"],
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
