"""Fixtures of the storage tests: empty indexes, and both SQL code paths."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from viewfinder.storage import database, inverted_file
from viewfinder.storage.index_store import IndexStore


@pytest.fixture
def store(tmp_path) -> Iterator[IndexStore]:
    s = IndexStore(tmp_path / "index.sqlite")
    yield s
    s.close()


@pytest.fixture(params=["raw", "sqlalchemy"])
def sql_path(request, monkeypatch) -> str:
    """Run a test once through the DB-API fast path and once through portable SQLAlchemy
    Core statements (the path other backends take)."""
    if request.param == "sqlalchemy":
        monkeypatch.setattr(database, "sqlite_connection", lambda conn: None)
        monkeypatch.setattr(inverted_file, "sqlite_connection", lambda conn: None)
    return request.param
