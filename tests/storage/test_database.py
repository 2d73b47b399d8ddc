"""Engine creation: paths versus URLs, SQLite pragmas, table creation, bulk inserts."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from sqlalchemy import Column, Engine, Integer, MetaData, Table, func, inspect, select

from viewfinder.storage import database
from viewfinder.storage.database import (
    database_url,
    insert_many,
    masked_url,
    open_engine,
    sqlite_connection,
)
from viewfinder.storage.schema import metadata

TABLES = {
    "meta",
    "descriptor_codes",
    "images",
    "keypoints",
    "thumbnails",
    "vocabulary",
    "weighting",
    "postings",
}

#: A two-column table of the tests' own, made beside the index's tables.
scratch = Table(
    "scratch",
    MetaData(),
    Column("key", Integer, primary_key=True, autoincrement=False),
    Column("value", Integer, nullable=False),
)


@contextmanager
def _with_scratch(target) -> Iterator[Engine]:
    with _opened(target) as engine:
        scratch.create(engine, checkfirst=True)
        yield engine


@contextmanager
def _opened(target, **kwargs) -> Iterator[Engine]:
    """`open_engine(target, **kwargs)`, disposed of on the way out."""
    engine = open_engine(target, **kwargs)
    try:
        yield engine
    finally:
        engine.dispose()


def test_a_path_means_sqlite_with_an_absolute_path(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert database_url("index.sqlite") == f"sqlite:///{tmp_path.resolve() / 'index.sqlite'}"
    assert database_url(tmp_path / "a" / "b.db") == f"sqlite:///{tmp_path.resolve() / 'a' / 'b.db'}"
    assert database_url("sub/../x.db") == f"sqlite:///{tmp_path.resolve() / 'x.db'}"


def test_a_home_relative_path_is_expanded(monkeypatch, tmp_path):
    monkeypatch.setenv("HOME", str(tmp_path))
    assert database_url("~/idx.sqlite") == f"sqlite:///{tmp_path.resolve() / 'idx.sqlite'}"


@pytest.mark.parametrize(
    "url",
    [
        "sqlite://",
        "sqlite:///relative.db",
        "sqlite:////abs/path.db",
        "postgresql+psycopg://user:pw@host:5432/viewfinder",
    ],
)
def test_a_url_is_kept_as_it_is(url):
    assert database_url(url) == url


def test_open_engine_creates_the_folder_and_every_table(tmp_path):
    path = tmp_path / "deep" / "er" / "index.sqlite"
    with _opened(path) as engine:
        assert path.exists()
        assert set(inspect(engine).get_table_names()) == TABLES == set(metadata.tables)


def test_sqlite_runs_in_wal_mode_with_foreign_keys(tmp_path):
    with _opened(tmp_path / "index.sqlite") as engine:
        with engine.connect() as conn:
            assert conn.exec_driver_sql("PRAGMA journal_mode").scalar().lower() == "wal"
            assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
            assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() == 30000
        assert Path(str(tmp_path / "index.sqlite") + "-wal").exists()


def test_every_pooled_connection_is_configured(tmp_path):
    with _opened(tmp_path / "index.sqlite") as engine, engine.connect() as a, engine.connect() as b:
        for conn in (a, b):  # two DB-API connections
            assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1


def test_open_engine_creates_every_table_on_each_backend(index_location):
    with _opened(index_location) as engine:
        assert set(inspect(engine).get_table_names()) == TABLES
    with _opened(index_location) as engine:  # a second time: nothing to create, nothing fails
        assert set(inspect(engine).get_table_names()) == TABLES


def test_open_engine_without_create_makes_no_tables(tmp_path):
    with _opened(tmp_path / "empty.sqlite", create=False) as engine:
        assert inspect(engine).get_table_names() == []


def test_reopening_keeps_existing_tables_and_rows(index_location):
    with _with_scratch(index_location) as engine, engine.begin() as conn:
        insert_many(conn, scratch, [(1, 3)])
    with _opened(index_location) as engine, engine.connect() as conn:
        assert conn.execute(select(scratch.c.value)).scalar_one() == 3


def test_in_memory_url_works():
    with _opened("sqlite://") as engine:
        assert set(inspect(engine).get_table_names()) == TABLES


def test_sqlite_connection_is_the_dbapi_connection(tmp_path):
    with _opened(tmp_path / "index.sqlite") as engine, engine.connect() as conn:
        raw = sqlite_connection(conn)
        assert raw is not None and raw.execute("SELECT 1").fetchone() == (1,)


@pytest.mark.parametrize("fast_path", [True, False])
def test_insert_many_inserts_every_row_across_chunks(
    index_location, backend, monkeypatch, fast_path
):
    """On PostgreSQL both cases take the portable path (it has no other); the large one
    crosses a chunk there too."""
    if not fast_path:
        monkeypatch.setattr(database, "sqlite_connection", lambda conn: None)
    rows = (
        [(w, w % 7 + 1) for w in range(50_000 + 123)] if fast_path else [(w, 2) for w in range(300)]
    )
    with _with_scratch(index_location) as engine:
        with engine.begin() as conn:
            insert_many(conn, scratch, rows)
        with engine.connect() as conn:
            assert conn.execute(select(func.count()).select_from(scratch)).scalar_one() == len(rows)
            assert conn.execute(select(func.sum(scratch.c.value))).scalar_one() == sum(
                r[1] for r in rows
            )


def test_insert_many_shares_the_transaction(index_location):
    with _with_scratch(index_location) as engine:
        with pytest.raises(RuntimeError):
            with engine.begin() as conn:
                insert_many(conn, scratch, [(1, 1), (2, 2)])
                raise RuntimeError("abort")
        with engine.connect() as conn:
            assert conn.execute(select(func.count()).select_from(scratch)).scalar_one() == 0


@pytest.mark.parametrize(
    "url",
    [
        "postgresql+psycopg://user:hunter2@db:5432/vf",
        "postgresql+psycopg://user:p%40ss:w0rd@db/vf",
        "postgresql://user:pa@ss@db/vf",
        "postgresql+psycopg://user:hunter2@db:notaport/vf",
        "postgresql+psycopg://db/vf?sslmode=require&password=hunter2",
    ],
)
def test_masked_url_hides_every_form_of_password(url: str) -> None:
    masked = masked_url(url)
    assert (
        "hunter2" not in masked
        and "ss@db" not in masked
        and "w0rd" not in masked
        and "***" in masked
    )
    assert masked.split("://")[0] == url.split("://")[0] and "db" in masked


def test_masked_url_keeps_paths_and_urls_without_password() -> None:
    for location in (
        "index.sqlite",
        "/data/index.sqlite",
        "sqlite:////data/index.sqlite",
        "postgresql+psycopg://user@db/vf",
    ):
        assert masked_url(location) == location
