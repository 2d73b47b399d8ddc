"""Storage faults named (`database.storage_fault`) from real failures of each backend, and
an SQLite index that cannot be written opened read-only (`database.sqlite_access`)."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest
from mounts import immutable, read_only_view
from sqlalchemy import event, text
from synthetic_entries import make_entry

from viewfinder.storage.database import FaultKind, SqliteAccess, sqlite_access, storage_fault
from viewfinder.storage.index_store import IndexStore


def _fault_of(action) -> FaultKind | None:  # noqa: ANN001 — a callable that must fail
    with pytest.raises(Exception) as caught:
        action()
    fault = storage_fault(caught.value)
    return fault.kind if fault else None


def _filled(tmp_path: Path, name: str = "index.sqlite") -> Path:
    """A closed SQLite index holding one image (its WAL checkpointed away)."""
    store = IndexStore(tmp_path / "src" / name)
    store.add_images([make_entry("a", [1, 2, 3])], [(1.0, 1.0)])
    store.close()
    return tmp_path / "src" / name


def test_a_full_sqlite_database_is_no_space(tmp_path: Path) -> None:
    store = IndexStore(tmp_path / "index.sqlite")
    store.engine.dispose()
    # SQLite's own page limit gives the error of a full disk (SQLITE_FULL), as a full file
    # system does.
    event.listen(store.engine, "connect", lambda conn, _: conn.execute("PRAGMA max_page_count=40"))
    assert _fault_of(lambda: store.set_meta("big", "x" * 400_000)) is FaultKind.NO_SPACE
    assert (
        store.get_meta("big") is None and store.count_images() == 0
    )  # nothing written, reads work
    store.close()


def test_a_locked_sqlite_database_is_busy(tmp_path: Path) -> None:
    path = _filled(tmp_path)
    holder = sqlite3.connect(path, isolation_level=None)
    holder.execute("BEGIN IMMEDIATE")
    try:
        other = sqlite3.connect(path, timeout=0)
        assert _fault_of(lambda: other.execute("BEGIN IMMEDIATE")) is FaultKind.BUSY
        other.close()
    finally:
        holder.rollback()
        holder.close()


def test_a_bug_is_no_storage_fault(tmp_path: Path) -> None:
    store = IndexStore(tmp_path / "index.sqlite")
    with store.engine.connect() as conn:
        assert _fault_of(lambda: conn.execute(text("SELECT * FROM no_such_table"))) is None
    store.close()
    assert storage_fault(ValueError("not storage")) is None


@pytest.mark.parametrize("place", ["read_only_mount", "immutable_file"])
def test_an_sqlite_index_that_cannot_be_written_is_opened_read_only(
    tmp_path: Path, place: str
) -> None:
    source = _filled(tmp_path)
    if place == "read_only_mount":
        context, expected = read_only_view(source.parent, tmp_path / "view"), SqliteAccess.IMMUTABLE
    else:
        context, expected = immutable(source), SqliteAccess.READ_ONLY
    with context as where:
        path = where / source.name if place == "read_only_mount" else where
        assert sqlite_access(path) is expected
        store = IndexStore(path, create=False)
        try:
            assert store.count_images() == 1 and store.get_image("a").num_features == 3
            assert _fault_of(lambda: store.set_meta("note", "x")) is FaultKind.READ_ONLY
            assert _fault_of(lambda: store.delete_image("a")) is FaultKind.READ_ONLY
            assert store.count_images() == 1
        finally:
            store.close()


def test_a_read_only_mount_with_a_write_ahead_log_is_read_through_it(tmp_path: Path) -> None:
    """A log left beside the file (a writer elsewhere) must be read, not ignored as
    `immutable` would: the read-only mode sees the images it holds."""
    source = _filled(tmp_path, "odd name ?#%.sqlite")
    writer = IndexStore(source)
    writer.add_images(
        [make_entry("b", [4])], [(1.0, 1.0)]
    )  # stays in the WAL while `writer` is open
    try:
        assert Path(f"{source}-wal").stat().st_size > 0
        with read_only_view(source.parent, tmp_path / "view") as view:
            path = view / source.name
            assert sqlite_access(path) is SqliteAccess.READ_ONLY
            reader = IndexStore(path, create=False)
            assert reader.live_image_ids() == {"a", "b"}
            reader.close()
    finally:
        writer.close()


def test_postgresql_faults_are_named(postgres_url: str) -> None:
    store = IndexStore(postgres_url)
    store.add_images([make_entry("a", [1])], [(1.0, 1.0)])
    with store.engine.connect() as conn:
        conn.execute(text("SET TRANSACTION READ ONLY"))
        assert (
            _fault_of(lambda: conn.execute(text("UPDATE meta SET value = value")))
            is FaultKind.READ_ONLY
        )
        conn.rollback()
    with store.engine.connect() as holder, store.engine.connect() as other:
        holder.execute(text("SELECT * FROM meta FOR UPDATE"))
        other.execute(text("SET lock_timeout = '50ms'"))
        assert (
            _fault_of(lambda: other.execute(text("SELECT * FROM meta FOR UPDATE")))
            is FaultKind.BUSY
        )
        other.rollback()
        holder.rollback()
    store.close()
