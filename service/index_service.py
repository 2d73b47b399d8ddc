"""The open index behind the HTTP API: one `IndexService` per server process.

It owns the process's `IndexStore`, `Indexer` and `Searcher` and is shared by all
requests, which call it from threadpool threads (the work is CPU-bound and must not run on
the event loop).

Consistency. Every write (add, replace, delete) is committed in one transaction before its
HTTP response is sent, and each search reads the index's generation counter
(`IndexStore.generation`) before ranking and refreshes the per-image table when it
changed. So with any number of worker processes on one SQLite file (WAL mode), a request
that *starts* after a write's response was received sees that write, whichever worker
serves it; a search already running when the write commits may still answer without it.
Writes are serialised within a process by a lock and across processes by SQLite's write
lock (waiting up to its busy timeout).
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from indexer.features import FeatureOptions, extract_features
from indexer.indexing import Indexer, IndexingOptions, prepare_entry
from service.search import Searcher, SearchOptions, SearchResult
from storage.catalogue import ImageRecord, NewImage
from storage.index_store import IndexStore


@dataclass(frozen=True)
class ServiceOptions:
    """How the service processes images."""

    indexing: IndexingOptions = field(default_factory=IndexingOptions)  # decoding, SIFT, thumbnails
    max_parallel_jobs: int = 0  # images decoded and searched at once per process; 0 = one per CPU core


@dataclass(frozen=True)
class QueryOutcome:
    """A search's result and the query image's size (px, EXIF orientation applied)."""

    result: SearchResult
    width: int
    height: int


class NoFeaturesError(ValueError):
    """The image decodes but has no local features, so it could never be found."""


class IndexService:
    """Adds, deletes, lists and searches the images of one index."""

    def __init__(self, store: IndexStore, options: ServiceOptions = ServiceOptions()) -> None:
        self.store = store
        self.options = options
        self.indexer = Indexer(store, options.indexing)
        self.searcher = Searcher(store, options.indexing.features)
        self._write_lock = threading.Lock()
        self._jobs = threading.BoundedSemaphore(options.max_parallel_jobs or os.cpu_count() or 1)

    @classmethod
    def open(cls, location: str, options: ServiceOptions = ServiceOptions()) -> IndexService:
        """Open an existing index; raises `IndexStoreError` when it is missing or has no vocabulary."""
        store = IndexStore(location, create=False)
        try:
            return cls(store, options)
        except Exception:
            store.close()
            raise

    def close(self) -> None:
        self.store.close()

    @property
    def feature_options(self) -> FeatureOptions:
        return self.options.indexing.features

    # -- writes ----------------------------------------------------------------------
    def add(self, image_id: str, data: bytes, metadata: dict[str, Any] | None = None) -> tuple[NewImage, bool]:
        """Index `data` as `image_id` (replacing an image of that id); committed on return.

        Returns the entry and whether an image was replaced. Raises `ImageDecodeError`
        for bad bytes and `NoFeaturesError` for an image without features.
        """
        with self._jobs:
            entry = prepare_entry(image_id, data, self.indexer.tree, self.indexer.options, metadata=metadata)
        if len(entry.words) == 0:
            raise NoFeaturesError("the image has no local features (too flat or too small) and could never be found")
        with self._write_lock:
            replaced = self.store.get_image(image_id) is not None
            self.indexer.add_entries([entry])
        return entry, replaced

    def delete(self, image_id: str) -> bool:
        """Remove `image_id` from every later result; False when it is not indexed."""
        with self._write_lock:
            return self.indexer.delete(image_id)

    # -- reads -----------------------------------------------------------------------
    def search(self, data: bytes, options: SearchOptions,
               roi: tuple[float, float, float, float] | None = None) -> QueryOutcome:
        """Search with image bytes; raises `ImageDecodeError` for bad bytes."""
        with self._jobs:
            start = time.perf_counter()
            features = extract_features(data, self.feature_options)
            extract_ms = (time.perf_counter() - start) * 1e3
            result = self.searcher.search_features(features, options, roi, extract_ms)
        return QueryOutcome(result, features.width, features.height)

    def get(self, image_id: str) -> ImageRecord | None:
        return self.store.get_image(image_id)

    def page(self, offset: int, limit: int) -> tuple[list[ImageRecord], int]:
        """Records `offset … offset + limit` in the order they were added, and the total."""
        return self.store.list_images(offset, limit), self.store.count_images()

    def thumbnail(self, image_id: str) -> bytes | None:
        return self.store.thumbnail(image_id)

    def stats(self) -> dict[str, Any]:
        return {"images": self.store.count_images(), "features": self.store.count_features(),
                "vocabulary_size": int(self.searcher.tree.num_words), "index_bytes": self.store.size_bytes(),
                "generation": self.store.generation()}

    def ping(self) -> None:
        """Raise when the index cannot be read."""
        self.store.generation()
