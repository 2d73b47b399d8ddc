"""Engine creation: any SQLAlchemy URL, or a file path meaning SQLite (the default)."""

from __future__ import annotations

from pathlib import Path

from sqlalchemy import Connection, Engine, Table, create_engine, event, insert

from storage.schema import metadata


def database_url(location: str | Path) -> str:
    """Turn a path (`index.sqlite`) or an SQLAlchemy URL into an SQLAlchemy URL."""
    text = str(location)
    if "://" in text:
        return text
    return f"sqlite:///{Path(text).expanduser().resolve()}"


def _configure_sqlite(dbapi_connection, _record) -> None:  # noqa: ANN001 (DB-API objects)
    cursor = dbapi_connection.cursor()
    # WAL lets readers (search workers) proceed while a writer commits a batch.
    cursor.execute("PRAGMA journal_mode=WAL")
    cursor.execute("PRAGMA synchronous=NORMAL")
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.execute("PRAGMA busy_timeout=30000")
    cursor.execute("PRAGMA cache_size=-262144")  # 256 MiB page cache
    cursor.close()


def open_engine(location: str | Path, create: bool = True) -> Engine:
    """Create an engine for `location` and, when `create`, the tables that are missing."""
    url = database_url(location)
    if url.startswith("sqlite:///") and create:
        Path(url[len("sqlite:///"):]).parent.mkdir(parents=True, exist_ok=True)
    engine = create_engine(url, future=True)
    if engine.dialect.name == "sqlite":
        event.listen(engine, "connect", _configure_sqlite)
    if create:
        metadata.create_all(engine)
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
