"""Engine creation: paths versus URLs, SQLite pragmas, table creation, bulk inserts."""

from __future__ import annotations

from pathlib import Path

import pytest
from sqlalchemy import func, inspect, select

from storage import database
from storage.database import database_url, insert_many, open_engine, sqlite_connection
from storage.schema import metadata, word_stats

TABLES = {"meta", "images", "keypoints", "thumbnails", "vocabulary", "word_stats", "postings"}


def test_a_path_means_sqlite_with_an_absolute_path(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert database_url("index.sqlite") == f"sqlite:///{tmp_path.resolve() / 'index.sqlite'}"
    assert database_url(tmp_path / "a" / "b.db") == f"sqlite:///{tmp_path.resolve() / 'a' / 'b.db'}"
    assert database_url("sub/../x.db") == f"sqlite:///{tmp_path.resolve() / 'x.db'}"


def test_a_home_relative_path_is_expanded(monkeypatch, tmp_path):
    monkeypatch.setenv("HOME", str(tmp_path))
    assert database_url("~/idx.sqlite") == f"sqlite:///{tmp_path.resolve() / 'idx.sqlite'}"


@pytest.mark.parametrize("url", ["sqlite://", "sqlite:///relative.db", "sqlite:////abs/path.db",
                                 "postgresql+psycopg://user:pw@host:5432/viewfinder"])
def test_a_url_is_kept_as_it_is(url):
    assert database_url(url) == url


def test_open_engine_creates_the_folder_and_every_table(tmp_path):
    path = tmp_path / "deep" / "er" / "index.sqlite"
    engine = open_engine(path)
    try:
        assert path.exists()
        assert set(inspect(engine).get_table_names()) == TABLES == set(metadata.tables)
    finally:
        engine.dispose()


def test_sqlite_runs_in_wal_mode_with_foreign_keys(tmp_path):
    engine = open_engine(tmp_path / "index.sqlite")
    try:
        with engine.connect() as conn:
            assert conn.exec_driver_sql("PRAGMA journal_mode").scalar().lower() == "wal"
            assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
            assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() == 30000
        assert Path(str(tmp_path / "index.sqlite") + "-wal").exists()
    finally:
        engine.dispose()


def test_every_pooled_connection_is_configured(tmp_path):
    engine = open_engine(tmp_path / "index.sqlite")
    try:
        with engine.connect() as a, engine.connect() as b:  # two DB-API connections
            for conn in (a, b):
                assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
    finally:
        engine.dispose()


def test_open_engine_without_create_makes_no_tables(tmp_path):
    engine = open_engine(tmp_path / "empty.sqlite", create=False)
    try:
        assert inspect(engine).get_table_names() == []
    finally:
        engine.dispose()


def test_reopening_keeps_existing_tables_and_rows(tmp_path):
    engine = open_engine(tmp_path / "index.sqlite")
    with engine.begin() as conn:
        insert_many(conn, word_stats, [(1, 3)])
    engine.dispose()
    engine = open_engine(tmp_path / "index.sqlite")
    try:
        with engine.connect() as conn:
            assert conn.execute(select(word_stats.c.df)).scalar_one() == 3
    finally:
        engine.dispose()


def test_in_memory_url_works():
    engine = open_engine("sqlite://")
    try:
        assert set(inspect(engine).get_table_names()) == TABLES
    finally:
        engine.dispose()


def test_sqlite_connection_is_the_dbapi_connection(tmp_path):
    engine = open_engine(tmp_path / "index.sqlite")
    try:
        with engine.connect() as conn:
            raw = sqlite_connection(conn)
            assert raw is not None and raw.execute("SELECT 1").fetchone() == (1,)
    finally:
        engine.dispose()


@pytest.mark.parametrize("fast_path", [True, False])
def test_insert_many_inserts_every_row_across_chunks(tmp_path, monkeypatch, fast_path):
    if not fast_path:
        monkeypatch.setattr(database, "sqlite_connection", lambda conn: None)
    engine = open_engine(tmp_path / "index.sqlite")
    rows = [(w, w % 7 + 1) for w in range(50_000 + 123)] if fast_path else [(w, 2) for w in range(300)]
    try:
        with engine.begin() as conn:
            insert_many(conn, word_stats, rows)
        with engine.connect() as conn:
            assert conn.execute(select(func.count()).select_from(word_stats)).scalar_one() == len(rows)
            assert conn.execute(select(func.sum(word_stats.c.df))).scalar_one() == sum(r[1] for r in rows)
    finally:
        engine.dispose()


def test_insert_many_shares_the_transaction(tmp_path):
    engine = open_engine(tmp_path / "index.sqlite")
    try:
        with pytest.raises(RuntimeError):
            with engine.begin() as conn:
                insert_many(conn, word_stats, [(1, 1), (2, 2)])
                raise RuntimeError("abort")
        with engine.connect() as conn:
            assert conn.execute(select(func.count()).select_from(word_stats)).scalar_one() == 0
    finally:
        engine.dispose()
