"""Fixtures of the storage tests: empty indexes on every backend, and both SQL code paths."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from viewfinder.storage import database, inverted_file
from viewfinder.storage.index_store import IndexStore


@pytest.fixture
def store(index_location: str) -> Iterator[IndexStore]:
    """An empty index on each backend (`backend`)."""
    s = IndexStore(index_location)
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


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The DB-API fast path is SQLite's: a PostgreSQL case of it would repeat the portable one."""
    dropped = [
        item
        for item in items
        if getattr(item, "callspec", None) is not None
        and item.callspec.params.get("backend") == "postgresql"
        and item.callspec.params.get("sql_path") == "raw"
    ]
    if dropped:
        config.hook.pytest_deselected(items=dropped)
        items[:] = [item for item in items if item not in dropped]
