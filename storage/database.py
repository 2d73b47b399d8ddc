"""Engine creation: any SQLAlchemy URL, or a file path meaning SQLite (the default).

SQLite runs in WAL mode so that readers proceed while a writer commits a batch. The
pysqlite driver's own transaction handling is switched off and every SQLAlchemy
transaction starts with an explicit `BEGIN` (the recipe of SQLAlchemy's SQLite dialect
documentation, "Serializable isolation / Savepoints / Transactional DDL"): a read
transaction then sees one snapshot of the index from its first statement to its end,
which the driver's default (a transaction only around writes) does not give.

On PostgreSQL (psycopg 3, `postgresql+psycopg://user:password@host/db`) transactions keep
the server's default isolation, READ COMMITTED: every write transaction of an index starts
by updating its generation row, which serialises writers as SQLite's lock does, and reads
that need one snapshot ask for REPEATABLE READ themselves (`IndexStore.read`). What SQLite
accepts and PostgreSQL refuses (a NUL character in text, integers past a column's type,
NaN in JSON) is refused or mapped to "not found" before a query is sent
(`catalogue.check_storable`), so both backends answer alike.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager
from functools import partial
from pathlib import Path
from typing import Any

from sqlalchemy import (URL, Connection, Engine, Table, create_engine, event, insert, make_url, select, text,
                        update)
from sqlalchemy.dialects import postgresql, sqlite

from viewfinder.storage.schema import metadata

#: Key of the PostgreSQL advisory lock held while the tables are created, so that two
#: processes creating one index at once do not both issue `CREATE TABLE` (PostgreSQL's
#: catalogue refuses the second with a unique violation, SQLite's lock serialises them).
_CREATE_LOCK_KEY = 0x76696577  # "view"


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


#: `scheme://user:password@`: the password runs to the authority's last `@` (one typed
#: unescaped still ends there), the authority to the first `/`, `?` or `#` after it.
_PASSWORD = re.compile(r"^(?P<head>[\w.+-]+://[^/?#@:]*:)[^/?#]*(?P<at>@)")
#: A password given as a query parameter (`?password=…`, which libpq also reads).
_PASSWORD_PARAMETER = re.compile(r"(?P<head>[?&]password=)[^&#]*", re.IGNORECASE)


def masked_url(url: str | URL | Path) -> str:
    """`url` with its password replaced by `***`, for anything logged or printed; a path
    (an SQLite file) is returned as it is. Textual, so that it works on a URL SQLAlchemy
    cannot parse too."""
    if isinstance(url, URL):
        return url.render_as_string(hide_password=True)
    text = _PASSWORD.sub(r"\g<head>***\g<at>", str(url))
    return _PASSWORD_PARAMETER.sub(r"\g<head>***", text) if "://" in text else text


def _configure_sqlite(dbapi_connection, _record, create: bool = True) -> None:  # noqa: ANN001 (DB-API objects)
    dbapi_connection.isolation_level = None  # SQLAlchemy's "begin" event emits BEGIN instead
    cursor = dbapi_connection.cursor()
    # First: switching to WAL needs a lock that another connection may hold for a moment.
    cursor.execute("PRAGMA busy_timeout=30000")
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
    cursor.execute("PRAGMA cache_size=-262144")  # 256 MiB page cache
    cursor.close()


#: Execution option naming the statement that begins an SQLite transaction (default `BEGIN`;
#: `BEGIN IMMEDIATE` takes the write lock at once, for a transaction that reads before it writes).
SQLITE_BEGIN = "viewfinder_sqlite_begin"


def _begin_sqlite(conn: Connection) -> None:
    conn.exec_driver_sql(conn.get_execution_options().get(SQLITE_BEGIN, "BEGIN"))


def write_transaction(engine: Engine) -> AbstractContextManager[Connection]:
    """A transaction that holds the database's write lock before its first statement reads
    (SQLite: `BEGIN IMMEDIATE`; a deferred transaction that reads, then writes after another
    connection committed, fails at once with "database is locked"). On PostgreSQL a plain
    transaction: its writers lock rows, not the database."""
    if engine.dialect.name != "sqlite":
        return engine.begin()
    return _immediate(engine)


@contextmanager
def _immediate(engine: Engine) -> Iterator[Connection]:
    with engine.connect() as conn:
        conn = conn.execution_options(**{SQLITE_BEGIN: "BEGIN IMMEDIATE"})
        with conn.begin():
            yield conn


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
            _create_tables(engine)
        except Exception:
            engine.dispose()
            raise
    return engine


def _create_tables(engine: Engine) -> None:
    """Create the tables that are missing, in one transaction that excludes any other
    process creating them (SQLite's write lock; on PostgreSQL, whose DDL is transactional,
    an advisory lock), so that two processes opening a new index at once both succeed."""
    if engine.dialect.name not in ("sqlite", "postgresql"):
        metadata.create_all(engine)
        return
    with write_transaction(engine) as conn:
        if conn.dialect.name == "postgresql":
            conn.execute(text("SELECT pg_advisory_xact_lock(:key)"), {"key": _CREATE_LOCK_KEY})
        metadata.create_all(conn)


def upsert(conn: Connection, table: Table, values: dict[str, Any], changes: dict[str, Any] | None) -> None:
    """Insert the row `values` into `table` or, when a row with its primary key exists,
    apply `changes` (column → value or SQL expression over the stored row) to that row
    (`None`: leave it as it is).

    One `INSERT … ON CONFLICT DO UPDATE` statement on SQLite and PostgreSQL, so that it is
    atomic under concurrent writers: on PostgreSQL an `UPDATE` that finds no row takes no
    lock, and two transactions that both then `INSERT` the key collide.
    """
    keys = [c.name for c in table.primary_key.columns]
    dialect = {"postgresql": postgresql, "sqlite": sqlite}.get(conn.dialect.name)
    if dialect is not None:
        statement = dialect.insert(table).values(**values)
        conn.execute(statement.on_conflict_do_nothing(index_elements=keys) if changes is None
                     else statement.on_conflict_do_update(index_elements=keys, set_=changes))
        return
    where = [table.c[k] == values[k] for k in keys]
    if changes is None:
        if conn.execute(select(*table.primary_key.columns).where(*where)).first() is None:
            conn.execute(insert(table).values(**values))
    elif conn.execute(update(table).where(*where).values(**changes)).rowcount == 0:
        conn.execute(insert(table).values(**values))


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
