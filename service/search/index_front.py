"""`IndexFront`: the methods of an index that turn an upload into a query or an entry,
shared by `VisualIndex` (one index) and `ShardedIndex` (its shards as one). Each supplies
the view a query reads (`view`), its vocabulary and settings, the threads that verify, and
how an entry is written (`add_entry`); a sharded index also says which shards answered
(`_answered`).
"""

from __future__ import annotations

import time
from concurrent.futures import Executor
from contextlib import AbstractContextManager
from typing import Any

from viewfinder.indexer.features import FeatureOptions, Features, extract_features
from viewfinder.indexer.indexing import IndexingOptions, IndexSettings, prepare_entry
from viewfinder.indexer.vocabulary import VocabularyTree
from viewfinder.service.search.index_view import SearchView
from viewfinder.service.search.query import Query, SearchOptions, SearchResult
from viewfinder.service.search.region import Roi
from viewfinder.storage.catalogue import NewImage


class NoFeaturesError(ValueError):
    """The image decodes but has no local features, so it could never be found."""


def checked_entry(
    image_id: str,
    data: bytes,
    tree: VocabularyTree,
    indexing: IndexingOptions,
    metadata: dict[str, Any] | None = None,
    source_path: str | None = None,
) -> NewImage:
    """Decode, extract and quantise one image for an index of `tree` and `indexing` (no
    write). Raises `ImageDecodeError` for bad bytes and `NoFeaturesError` for an image
    without features."""
    entry = prepare_entry(
        image_id, data, tree, indexing, source_path=source_path, metadata=metadata
    )
    if len(entry.words) == 0:
        raise NoFeaturesError(
            "the image has no local features (too flat or too small) and could never be found"
        )
    return entry


class IndexFront:
    """Extraction, entries and searches over what the subclass supplies (see the module
    docstring)."""

    _verifier: Executor | None

    @property
    def settings(self) -> IndexSettings:  # pragma: no cover - supplied by the subclass
        raise NotImplementedError

    @property
    def feature_options(self) -> FeatureOptions:
        return self.settings.indexing.features

    def require_tree(self) -> VocabularyTree:  # pragma: no cover - supplied by the subclass
        raise NotImplementedError

    def view(self) -> AbstractContextManager[SearchView]:  # pragma: no cover - the subclass's
        raise NotImplementedError

    def add_entry(self, entry: NewImage) -> Any:  # pragma: no cover - supplied by the subclass
        raise NotImplementedError

    def _answered(self, view: SearchView, result: SearchResult) -> SearchResult:
        """`result` as the caller gets it, knowing the view it came from."""
        return result

    def extract(self, data: bytes, grey_side: int = 0) -> Features:
        """Features of image bytes, extracted as this index's images were (keeping the grey
        image shrunk to `grey_side` px when given, for edge verification)."""
        return extract_features(data, self.feature_options, grey_side)

    def prepare_entry(
        self,
        image_id: str,
        data: bytes,
        metadata: dict[str, Any] | None = None,
        source_path: str | None = None,
    ) -> NewImage:
        """Decode, extract and quantise one image (no write). Raises `ImageDecodeError` for
        bad bytes and `NoFeaturesError` for an image without features."""
        return checked_entry(
            image_id, data, self.require_tree(), self.settings.indexing, metadata, source_path
        )

    def add(
        self,
        image_id: str,
        data: bytes,
        metadata: dict[str, Any] | None = None,
        source_path: str | None = None,
    ) -> Any:
        """Index `data` as `image_id`, replacing an image of that id; committed on return
        (`add_entry`'s outcome)."""
        return self.add_entry(self.prepare_entry(image_id, data, metadata, source_path))

    def search(
        self, data: bytes, options: SearchOptions = SearchOptions(), roi: Roi | None = None
    ) -> SearchResult:
        """Search with image bytes; raises `ImageDecodeError` for bad bytes."""
        start = time.perf_counter()
        features = self.extract(data, options.grey_side)
        return self.search_features(features, options, roi, (time.perf_counter() - start) * 1e3)

    def search_features(
        self,
        features: Features,
        options: SearchOptions = SearchOptions(),
        roi: Roi | None = None,
        extract_ms: float = 0.0,
    ) -> SearchResult:
        """Search with features extracted by `extract` (or with the same settings); edge
        verification needs their grey image (`extract`'s `grey_side`)."""
        with self.view() as view:
            query = Query.for_features(view, features, options, roi, extract_ms, self._verifier)
            return self._answered(view, query.run())

    def search_indexed(
        self, image_id: str, options: SearchOptions = SearchOptions(), exclude_self: bool = True
    ) -> SearchResult | None:
        """Search with the indexed image `image_id`, from its stored words, signatures,
        keypoints and codes (no image bytes: see `viewfinder.service.search.query_terms`);
        the image itself is left out when `exclude_self`. None when it is not indexed."""
        max_side = self.feature_options.decode.max_side
        with self.view() as view:
            query = Query.for_indexed_image(
                view, image_id, max_side, options, exclude_self, self._verifier
            )
            return self._answered(view, query.run()) if query is not None else None
