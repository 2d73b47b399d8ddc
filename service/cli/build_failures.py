"""The images a `viewfinder build` could not index, recorded in the index.

They are kept in the index's meta table (one JSON object `image_id → reason` under
`FAILED_KEY`), so that a re-run of the build neither retries them silently (starting the
extraction workers for files that will fail again) nor forgets them: it says how many
failed before and retries them only when asked (`--retry-failed`).
"""

from __future__ import annotations

import json
from collections.abc import Iterable

from viewfinder.storage.index_store import IndexStore

#: Meta key of the record.
FAILED_KEY = "build.failed"


def load_failed(store: IndexStore) -> dict[str, str]:
    """The recorded failures, `image_id → reason` (empty when none or unreadable)."""
    text = store.get_meta(FAILED_KEY)
    if not text:
        return {}
    try:
        record = json.loads(text)
    except ValueError:
        return {}
    return {str(k): str(v) for k, v in record.items()} if isinstance(record, dict) else {}


def update_failed(
    store: IndexStore, before: dict[str, str], failed: Iterable[tuple[str, str]], indexed: set[str]
) -> dict[str, str]:
    """Record `before` updated with this run's `failed` `(image_id, reason)`, dropping the
    images now `indexed`; written only when it changed. Returns the new record."""
    record = {image_id: reason for image_id, reason in before.items() if image_id not in indexed}
    record.update(failed)
    if record != before:
        store.set_meta(FAILED_KEY, json.dumps(record, sort_keys=True))
    return record
