"""Viewfinder from Python: `viewfinder.open(location)` gives an `Index` to search, add to
and list (docs/python.md).

The names below are loaded on first use, so that importing a subpackage
(`viewfinder.storage`, the command line) does not import the search engine.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from viewfinder.images import ImageInfo
    from viewfinder.index import Index, open
    from viewfinder.indexer.decode import ImageDecodeError
    from viewfinder.query_image import ImageInput
    from viewfinder.results import Hit, SearchResult
    from viewfinder.service.search.index_front import NoFeaturesError
    from viewfinder.service.search.metadata_filter import FilterError
    from viewfinder.service.search.region import RoiError
    from viewfinder.service.search.visual_index import AddOutcome, PrepareSummary
    from viewfinder.storage.catalogue import MetadataError
    from viewfinder.storage.index_store import IndexStoreError
    from viewfinder.storage.shard_layout import ShardLayoutError

#: Public name → the module that defines it.
_EXPORTS = {
    "open": "viewfinder.index",
    "Index": "viewfinder.index",
    "SearchResult": "viewfinder.results",
    "Hit": "viewfinder.results",
    "ImageInfo": "viewfinder.images",
    "ImageInput": "viewfinder.query_image",
    "AddOutcome": "viewfinder.service.search.visual_index",
    "PrepareSummary": "viewfinder.service.search.visual_index",
    "IndexStoreError": "viewfinder.storage.index_store",
    "ShardLayoutError": "viewfinder.storage.shard_layout",
    "ImageDecodeError": "viewfinder.indexer.decode",
    "NoFeaturesError": "viewfinder.service.search.index_front",
    "MetadataError": "viewfinder.storage.catalogue",
    "FilterError": "viewfinder.service.search.metadata_filter",
    "RoiError": "viewfinder.service.search.region",
}

__all__ = [
    "AddOutcome",
    "FilterError",
    "Hit",
    "ImageDecodeError",
    "ImageInfo",
    "ImageInput",
    "Index",
    "IndexStoreError",
    "MetadataError",
    "NoFeaturesError",
    "PrepareSummary",
    "RoiError",
    "SearchResult",
    "ShardLayoutError",
    "open",
]


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'viewfinder' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return list(__all__)
