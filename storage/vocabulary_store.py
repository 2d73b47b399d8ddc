"""The vocabulary artifact: a serialised vocabulary tree with its version and parameters."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timezone
from typing import Any

from sqlalchemy import Connection, insert, select

from viewfinder.storage.schema import vocabulary


@dataclass(frozen=True)
class VocabularyArtifact:
    """Opaque bytes of a trained vocabulary plus what they were trained with."""

    data: bytes
    format_version: int
    num_words: int
    params: dict[str, Any]
    created_at: datetime | None = None


def save_vocabulary(conn: Connection, artifact: VocabularyArtifact) -> None:
    conn.execute(
        insert(vocabulary).values(
            format_version=artifact.format_version,
            num_words=artifact.num_words,
            params=artifact.params,
            data=artifact.data,
            created_at=datetime.now(timezone.utc),
        )
    )


def load_vocabulary(conn: Connection) -> VocabularyArtifact | None:
    """The most recently saved vocabulary, or None."""
    row = conn.execute(select(vocabulary).order_by(vocabulary.c.id.desc()).limit(1)).first()
    if row is None:
        return None
    m = row._mapping
    return VocabularyArtifact(
        m["data"], m["format_version"], m["num_words"], dict(m["params"]), m["created_at"]
    )
