"""`viewfinder.open` and the `Index` it returns: an index used from Python, in a script or
a notebook.

`Index` is a thin facade over the engine's `VisualIndex` (one index) or `ShardedIndex` (a
sharded one), which own the index's lifecycle (`viewfinder.service.search.visual_index`):
it takes images as paths, bytes or arrays (`viewfinder.query_image`), search settings as
keyword arguments (`viewfinder.search_options`), and answers with the HTTP API's names
(`viewfinder.results`, `viewfinder.images`). What it does not cover is on `engine`.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from typing import Any

from viewfinder.images import ImageInfo, iter_images
from viewfinder.query_image import ImageInput, image_data
from viewfinder.results import SearchResult
from viewfinder.search_options import DEFAULTS, FilterInput, search_options
from viewfinder.service.search.index_location import AnyIndex, open_index
from viewfinder.service.search.region import Roi, parse_roi
from viewfinder.service.search.verification import VerifyMode
from viewfinder.service.search.visual_index import AddOutcome, PrepareSummary
from viewfinder.storage.database import masked_url


def open(location: str | os.PathLike[str], *, upgrade: bool = False) -> Index:
    """Open the index at `location`: a SQLite file's path, an SQLAlchemy URL
    (`postgresql+psycopg://user:password@host/db`, `sqlite:///photos.sqlite`), or a sharded
    index's layout file (`shards.toml`). Opening writes nothing to the index, unless
    `upgrade` and its schema is older than this program's (it is then upgraded in place).

    Raises `IndexStoreError` when there is no index at `location`, when it cannot be
    reached, or when it has no vocabulary yet (build it first: `viewfinder build`), and
    `ShardLayoutError` for a layout file that is missing or wrong."""
    location = os.fspath(location)
    return Index(open_index(location, upgrade=upgrade), location)


class Index:
    """An open index: search it, add and delete images, list them. A context manager
    (`close` on exit); thread-safe, as the engine is."""

    def __init__(self, engine: AnyIndex, location: str = "") -> None:
        """Prefer `viewfinder.open`. `engine` is the `VisualIndex` or `ShardedIndex` to
        use, closed by `close`; `location` is where it was opened (for `repr`)."""
        self.engine = engine
        self.location = location

    # -- searching -----------------------------------------------------------------------
    def search(
        self,
        image: ImageInput,
        top_k: int = DEFAULTS.top_k,
        verify: VerifyMode | str = DEFAULTS.verify,
        roi: Roi | str | None = None,
        filter: FilterInput = None,
        matches: bool = False,
        **options: Any,
    ) -> SearchResult:
        """The collection images that show what `image` shows, best first.

        - `image`: a path, the bytes of an image file, or an `(H, W)` grey / `(H, W, 3)`
          BGR `uint8` array (`viewfinder.query_image.ImageInput`).
        - `top_k`: hits returned; `verify`: `"ransac"`, `"hough"` or `"none"`.
        - `roi`: `(x0, y0, x1, y1)` (or `"x0,y0,x1,y1"`), the part of the image to search
          with, in its pixels.
        - `filter`: `{key: value}`: only images whose metadata has each key with that value.
        - `matches`: each verified hit gets its inlier pairs (`Hit.matches`).
        - `options`: other search settings by name (`min_inliers`, `verified_only`,
          `expand`, `shortlist`, `matching`, `ranking`…: `viewfinder.search_options`).

        Raises `ImageDecodeError` for an image that cannot be decoded (or is too small or
        too large), `OSError` for a file that cannot be read, `RoiError`, `FilterError` or
        `ValueError` for a bad setting and `TypeError` for an unknown one."""
        searched = search_options(top_k, verify, filter, options, matches)
        region = parse_roi(roi)
        return SearchResult.of(self.engine.search(image_data(image).data, searched, region))

    def search_image(
        self,
        image_id: str,
        top_k: int = DEFAULTS.top_k,
        verify: VerifyMode | str = DEFAULTS.verify,
        filter: FilterInput = None,
        exclude_self: bool = True,
        matches: bool = False,
        **options: Any,
    ) -> SearchResult:
        """Search with the collection's image `image_id` ("more like this"), from what the
        index stores of it (no file is read); the image itself is left out of the hits
        when `exclude_self`. The other arguments as in `search`. Raises `KeyError` when
        `image_id` is not in the index."""
        searched = search_options(top_k, verify, filter, options, matches)
        result = self.engine.search_indexed(image_id, searched, exclude_self)
        if result is None:
            raise KeyError(f"no image {image_id!r} in the index")
        return SearchResult.of(result)

    # -- changing the collection ---------------------------------------------------------
    def add(
        self,
        image: ImageInput,
        image_id: str | None = None,
        metadata: dict[str, Any] | None = None,
    ) -> AddOutcome:
        """Index `image` (as in `search`) as `image_id`, replacing an image of that id;
        searchable and committed on return. `image_id` defaults to a file's name (it must
        be given for bytes or an array); `metadata` is a JSON object kept with the image
        (the filter's keys). Scores use the weighting of the last `prepare` until the next.

        Returns the `AddOutcome` (`image_id`, `num_features`, `replaced`). Raises
        `ImageDecodeError` for an image that cannot be decoded, `NoFeaturesError` for one
        without local features, `MetadataError` for metadata that cannot be stored, and
        `ValueError` for an id that cannot be (or is missing, for bytes or an array)."""
        given = image_data(image)
        if image_id is None:
            if given.path is None:
                raise ValueError("image_id is needed to add bytes or an array")
            image_id = given.path.name
        source_path = str(given.path) if given.path is not None else None
        return self.engine.add(image_id, given.data, metadata or {}, source_path)

    def delete(self, image_ids: str | Iterable[str]) -> int:
        """Remove the image `image_ids` (one id, or several) from every later result; the
        number removed (an id that is not indexed is skipped). Their space is reclaimed by
        the next `prepare`."""
        ids = [image_ids] if isinstance(image_ids, str) else list(image_ids)
        return sum(self.engine.delete(image_id) for image_id in ids)

    def prepare(self) -> PrepareSummary:
        """Freeze the weighting over the images now indexed (the idf and the stop list),
        merge posting segments and purge deleted images: run it after adding or deleting
        many. Returns the `PrepareSummary` (`num_images`, `num_weighted_words`,
        `bytes_before`, `bytes_after`, `seconds`)."""
        return self.engine.prepare()

    def update_metadata(self, image_id: str, metadata: dict[str, Any]) -> ImageInfo:
        """Replace the metadata of `image_id`; its updated `ImageInfo`. Raises `KeyError`
        when it is not in the index and `MetadataError` for metadata that cannot be
        stored."""
        record = self.engine.update_metadata(image_id, metadata)
        if record is None:
            raise KeyError(f"no image {image_id!r} in the index")
        return ImageInfo.of(record)

    # -- reading the collection ----------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        """Counts and state, with the keys of the HTTP API's `/v1/stats`: `images`,
        `features`, `vocabulary_size`, `index_bytes`, `generation`, `prepared_generation`,
        `added_since_prepare`, `deleted_since_prepare`, `segments` (and `shards`, for a
        sharded index)."""
        return self.engine.stats()

    def images(self) -> Iterator[ImageInfo]:
        """Every image of the collection (`ImageInfo`: `image_id`, `width`, `height`,
        `num_features`, `metadata`, `added_at`, `source_path`), in the order they were
        added (by shard, for a sharded index), read a page at a time."""
        return iter_images(self.engine)

    def get(self, image_id: str) -> ImageInfo | None:
        """The image `image_id`, or None when it is not in the index."""
        record = self.engine.get(image_id)
        return ImageInfo.of(record) if record is not None else None

    def thumbnail(self, image_id: str) -> bytes | None:
        """The JPEG thumbnail stored for `image_id`, or None (no such image, or an index
        built without thumbnails)."""
        return self.engine.thumbnail(image_id)

    def __len__(self) -> int:
        """Images in the collection."""
        return self.engine.page(0, 0)[1]

    def __contains__(self, image_id: object) -> bool:
        return isinstance(image_id, str) and self.engine.get(image_id) is not None

    # -- lifecycle -----------------------------------------------------------------------
    def close(self) -> None:
        self.engine.close()

    def __enter__(self) -> Index:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<viewfinder.Index {masked_url(self.location)!r} ({type(self.engine).__name__})>"
