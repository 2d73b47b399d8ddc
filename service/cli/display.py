"""How the commands print an index's figures: counts and sizes as a person reads them,
never a Python dict or repr."""

from __future__ import annotations

from typing import Any

from viewfinder.storage.database import masked_url


def megabytes(num_bytes: int | None) -> str:
    """`12.3 MB`, or `size unknown` (a database server does not say)."""
    return f"{num_bytes / 1e6:.1f} MB" if num_bytes is not None else "size unknown"


def plural(count: int, noun: str) -> str:
    """`1 image`, `2 images`."""
    return f"{count} {noun}{'' if count == 1 else 's'}"


def describe_index(location: str, description: dict[str, Any]) -> str:
    """One line from `IndexStore.describe()`: where the index is (`location` as the user
    gave it, a password masked, and the number of shards of a sharded index), what it
    holds, its size."""
    shards = f" ({plural(description['shards'], 'shard')})" if "shards" in description else ""
    return (
        f"{masked_url(location)}{shards}: {plural(description['images'], 'image')}, "
        f"{plural(description['features'], 'feature')}, "
        f"{plural(description['segments'], 'posting segment')}, "
        f"{megabytes(description['bytes'])}"
    )


#: `VisualIndex.stats()` keys, in the order and with the words `describe_stats` prints them.
_STATS_LABELS = {
    "images": "images",
    "features": "features",
    "vocabulary_size": "visual words",
    "index_bytes": "size",
    "generation": "write generation",
    "prepared_generation": "prepared at generation",
    "added_since_prepare": "added since prepare",
    "deleted_since_prepare": "deleted since prepare",
    "segments": "posting segments",
}


def describe_stats(stats: dict[str, Any]) -> list[str]:
    """Aligned `label: value` lines from `VisualIndex.stats()`."""
    width = max(len(label) for label in _STATS_LABELS.values())
    lines = []
    for key, label in _STATS_LABELS.items():
        value = stats.get(key)
        if key == "index_bytes":
            text = megabytes(value)
        elif key == "prepared_generation" and value is None:
            text = "never prepared"
        else:
            text = str(value)
        lines.append(f"{label + ':':<{width + 1}} {text}")
    return lines
