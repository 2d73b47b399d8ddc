"""Opening what a user names as an index: a SQLite file, an SQLAlchemy URL, or a shard
layout file (`.toml`, `viewfinder.storage.shard_layout`) describing a sharded index. Every
command that takes `--index` opens it here, so each accepts all three."""

from __future__ import annotations

from pathlib import Path

from viewfinder.indexer.decode import DecodeOptions
from viewfinder.service.search.sharded_index import ShardedIndex, ShardServing
from viewfinder.service.search.visual_index import VisualIndex
from viewfinder.storage.shard_layout import is_layout

__all__ = ["AnyIndex", "ShardServing", "create_index", "open_index"]

#: An index as the commands use it: one index or a sharded one (the same methods).
AnyIndex = VisualIndex | ShardedIndex


def open_index(
    location: str | Path,
    limits: DecodeOptions = DecodeOptions(),
    require_vocabulary: bool = True,
    upgrade: bool = False,
    serving: ShardServing = ShardServing(),
    resident_postings: bool | None = None,
) -> AnyIndex:
    """Open the existing index (or sharded index) at `location` (see `VisualIndex.open`);
    `serving` applies to a sharded index only, `resident_postings` to one index (or to
    each shard opened in this process): see `VisualIndex`."""
    if is_layout(location):
        return ShardedIndex.open(location, limits, require_vocabulary, upgrade, serving)
    if serving.cluster:
        raise ValueError(f"a cluster serves the shards of a sharded index: {location} is one index")
    return VisualIndex.open(
        location, limits, require_vocabulary, upgrade, resident_postings=resident_postings
    )


def create_index(location: str | Path, limits: DecodeOptions = DecodeOptions()) -> AnyIndex:
    """Open the index (or sharded index) at `location`, creating it (or its shards) empty
    when it does not exist (a layout file must: `viewfinder shards init` writes one)."""
    kind = ShardedIndex if is_layout(location) else VisualIndex
    return kind.create(location, limits)
