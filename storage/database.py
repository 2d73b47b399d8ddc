"""Engine creation: any SQLAlchemy URL, or a file path meaning SQLite (the default).

SQLite runs in WAL mode so that readers proceed while a writer commits a batch. The
pysqlite driver's own transaction handling is switched off and every SQLAlchemy
transaction starts with an explicit `BEGIN` (the recipe of SQLAlchemy's SQLite dialect
documentation, "Serializable isolation / Savepoints / Transactional DDL"): a read
transaction then sees one snapshot of the index from its first statement to its end,
which the driver's default (a transaction only around writes) does not give.
"""

from __future__ import annotations

from functools import partial
from pathlib import Path

from sqlalchemy import URL, Connection, Engine, Table, create_engine, event, insert, make_url

from viewfinder.storage.schema import metadata


def database_url(location: str | Path) -> str:
    """Turn a path (`index.sqlite`) or an SQLAlchemy URL into an SQLAlchemy URL."""
    text = str(location)
    if "://" in text:
        return text
    return f"sqlite:///{Path(text).expanduser().resolve()}"


def sqlite_file(url: str | URL) -> Path | None:
    """The database file of an SQLite URL; None for other backends and in-memory SQLite."""
    parsed = make_url(url)
    if parsed.get_backend_name() != "sqlite" or parsed.database in (None, "", ":memory:"):
        return None
    return Path(parsed.database)


def masked_url(url: str | URL) -> str:
    """`url` with its password replaced by `***`, for anything logged or printed."""
    return make_url(url).render_as_string(hide_password=True)


def _configure_sqlite(dbapi_connection, _record, create: bool = True) -> None:  # noqa: ANN001 (DB-API objects)
    dbapi_connection.isolation_level = None  # SQLAlchemy's "begin" event emits BEGIN instead
    cursor = dbapi_connection.cursor()
    if create:
        # Both persist in the file: set them only on a file that lacks them, since setting
        # them is a write (and opening only to read must write nothing).
        if cursor.execute("PRAGMA page_count").fetchone()[0] == 0:
            # Only a new, empty file can take it: freed pages can then be returned to the
            # file system by `PRAGMA incremental_vacuum` after a purge.
            cursor.execute("PRAGMA auto_vacuum=INCREMENTAL")
        if str(cursor.execute("PRAGMA journal_mode").fetchone()[0]).lower() != "wal":
            cursor.execute("PRAGMA journal_mode=WAL")
    cursor.execute("PRAGMA synchronous=NORMAL")
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.execute("PRAGMA busy_timeout=30000")
    cursor.execute("PRAGMA cache_size=-262144")  # 256 MiB page cache
    cursor.close()


def _begin_sqlite(conn: Connection) -> None:
    conn.exec_driver_sql("BEGIN")


def open_engine(location: str | Path, create: bool = True) -> Engine:
    """Create an engine for `location` and, when `create`, the tables that are missing."""
    url = database_url(location)
    path = sqlite_file(url)
    if path is not None and create:
        path.parent.mkdir(parents=True, exist_ok=True)
    engine = create_engine(url)
    if engine.dialect.name == "sqlite":
        event.listen(engine, "connect", partial(_configure_sqlite, create=create))
        event.listen(engine, "begin", _begin_sqlite)
    if create:
        try:
            metadata.create_all(engine)
        except Exception:
            engine.dispose()
            raise
    return engine


def sqlite_connection(conn: Connection):  # noqa: ANN202 — a DB-API connection
    """The DB-API connection under `conn` when it is SQLite, else None.

    Bulk posting traffic goes straight to it: SQLAlchemy's per-row parameter and result
    processing costs more than SQLite itself for millions of small blobs. It shares the
    SQLAlchemy connection's transaction.
    """
    return conn.connection.driver_connection if conn.dialect.name == "sqlite" else None


def insert_many(conn: Connection, table: Table, rows: list[tuple]) -> None:
    """Insert `rows` (tuples in column order) into `table` in chunks."""
    raw = sqlite_connection(conn)
    names = [c.name for c in table.columns]
    for start in range(0, len(rows), 50_000):
        chunk = rows[start:start + 50_000]
        if raw is not None:
            raw.executemany(f"INSERT INTO {table.name} ({', '.join(names)}) "
                            f"VALUES ({', '.join('?' * len(names))})", chunk)
        else:
            conn.execute(insert(table), [dict(zip(names, r)) for r in chunk])
