"""The collection's images as the Python API lists them: `ImageInfo`, one per image, with
the names of the HTTP API's `ImageInfo` (`viewfinder.service.api.schemas`)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from viewfinder.service.search.index_location import AnyIndex
from viewfinder.storage.catalogue import ImageRecord, utc

#: Records read from the index at a time by `iter_images`.
PAGE_SIZE = 500


@dataclass(frozen=True)
class ImageInfo:
    """One image of the collection."""

    image_id: str
    width: int  # of the original image, px
    height: int  # px
    num_features: int  # local features indexed
    metadata: dict[str, Any]
    added_at: datetime  # aware, UTC
    source_path: str | None  # the file it was indexed from, as given then (None for bytes)

    @classmethod
    def of(cls, record: ImageRecord) -> ImageInfo:
        return cls(
            image_id=record.image_id,
            width=record.width,
            height=record.height,
            num_features=record.num_features,
            metadata=dict(record.metadata),
            added_at=utc(record.added_at),
            source_path=record.source_path,
        )


def iter_images(index: AnyIndex, page_size: int = PAGE_SIZE) -> Iterator[ImageInfo]:
    """Every image of `index` in the order they were added (a sharded index: shard by
    shard), read `page_size` records at a time. Each page is read when it is reached: an
    image added or deleted meanwhile may be seen or missed."""
    offset = 0
    while True:
        records, _ = index.page(offset, page_size)
        if not records:
            return
        yield from (ImageInfo.of(record) for record in records)
        offset += len(records)
