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

An index opened only to read (`create=False`) whose SQLite file or folder cannot be written
(a read-only mount, an immutable file, a file the user may not write) is opened read-only:
with `mode=ro` when its write-ahead log is there to be read (or can be created beside it),
else as `immutable=1`, since reading a WAL database needs its `-shm` side file. Searches
then work and every write fails with SQLite's "read-only" error.

`storage_fault` names what a failed statement met, for either backend: no space left,
a read-only database, a lock held too long, or a database that cannot be reached.
"""

from __future__ import annotations

import enum
import errno
import os
import re
import sqlite3
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any
from urllib.parse import quote

from sqlalchemy import (
    URL,
    Connection,
    Engine,
    Table,
    create_engine,
    event,
    insert,
    make_url,
    select,
    text,
    update,
)
from sqlalchemy import exc as sa_exc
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
    # URL parsing would end the path at `?` or `#` and decode `%`: escape those three.
    path = (
        str(Path(text).expanduser().resolve())
        .replace("%", "%25")
        .replace("?", "%3F")
        .replace("#", "%23")
    )
    return f"sqlite:///{path}"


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


class SqliteAccess(enum.Enum):
    """How an SQLite file is opened."""

    READ_WRITE = "rw"
    READ_ONLY = "ro"  # `mode=ro`: reads the write-ahead log, sees other processes' commits
    IMMUTABLE = "immutable"  # `immutable=1`: no side file, no lock; nobody can be writing


def sqlite_access(path: Path) -> SqliteAccess:
    """How an existing SQLite index at `path` can be opened to read: read-write when the
    file and its folder can be written, else read-only (`mode=ro`) when its write-ahead log
    exists or the folder can hold one, else immutable (a read-only folder and no log: no
    process can be writing, since a writer needs the log beside the file)."""
    folder_writable = os.access(path.parent, os.W_OK)
    if os.access(path, os.W_OK) and folder_writable:
        return SqliteAccess.READ_WRITE
    if folder_writable or Path(f"{path}-wal").exists():
        return SqliteAccess.READ_ONLY
    return SqliteAccess.IMMUTABLE


def _sqlite_uri(path: Path, access: SqliteAccess) -> URL:
    """An SQLAlchemy URL opening `path` through an SQLite URI filename with `access`
    (built as an object: a parsed string would lose the percent-escapes of the path)."""
    option = {SqliteAccess.READ_ONLY: {"mode": "ro"}, SqliteAccess.IMMUTABLE: {"immutable": "1"}}[
        access
    ]
    return URL.create(
        "sqlite", database=f"file:{quote(str(path))}", query={**option, "uri": "true"}
    )


def open_engine(location: str | Path, create: bool = True) -> Engine:
    """Create an engine for `location` and, when `create`, the tables that are missing.
    Without `create`, an SQLite file that cannot be written is opened read-only
    (`sqlite_access`)."""
    url: str | URL = database_url(location)
    path = sqlite_file(url)
    if path is not None and create:
        path.parent.mkdir(parents=True, exist_ok=True)
    if path is not None and not create and path.exists():
        access = sqlite_access(path)
        if access is not SqliteAccess.READ_WRITE:
            url = _sqlite_uri(path, access)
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


def ensure_database(location: str) -> bool:
    """Create the PostgreSQL database that `location` (a `postgresql://` URL) names when
    the server has none of that name, connecting to the server's `postgres` database;
    whether one was created. Nothing for other locations."""
    url = make_url(database_url(location))
    if url.get_backend_name() != "postgresql" or not url.database:
        return False
    admin = create_engine(url.set(database="postgres"), isolation_level="AUTOCOMMIT")
    try:
        with admin.connect() as conn:
            exists = conn.execute(
                text("SELECT 1 FROM pg_database WHERE datname = :name"), {"name": url.database}
            ).first()
            if exists is not None:
                return False
            quoted = conn.dialect.identifier_preparer.quote(url.database)
            conn.execute(text(f"CREATE DATABASE {quoted}"))
            return True
    finally:
        admin.dispose()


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


def upsert(
    conn: Connection, table: Table, values: dict[str, Any], changes: dict[str, Any] | None
) -> None:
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
        conn.execute(
            statement.on_conflict_do_nothing(index_elements=keys)
            if changes is None
            else statement.on_conflict_do_update(index_elements=keys, set_=changes)
        )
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
        chunk = rows[start : start + 50_000]
        if raw is not None:
            raw.executemany(
                f"INSERT INTO {table.name} ({', '.join(names)}) "
                f"VALUES ({', '.join('?' * len(names))})",
                chunk,
            )
        else:
            conn.execute(insert(table), [dict(zip(names, r, strict=False)) for r in chunk])


class FaultKind(enum.Enum):
    """What a failed database statement met."""

    NO_SPACE = "no_space"  # the disk (or quota) is full: nothing was written
    READ_ONLY = "read_only"  # the database, its file or its folder cannot be written
    BUSY = "busy"  # another writer held a lock too long, or a transaction must be retried
    UNAVAILABLE = "unavailable"  # the database cannot be reached, opened or read


@dataclass(frozen=True)
class StorageFault:
    """A storage failure that is not the caller's fault, named: `kind` and the driver's `detail`."""

    kind: FaultKind
    detail: str


#: SQLite's primary result codes (`sqlite3_errcode() & 0xff`) and what they mean here.
_SQLITE_FAULTS = {
    13: FaultKind.NO_SPACE,  # SQLITE_FULL
    8: FaultKind.READ_ONLY,  # SQLITE_READONLY
    3: FaultKind.READ_ONLY,  # SQLITE_PERM
    5: FaultKind.BUSY,  # SQLITE_BUSY
    6: FaultKind.BUSY,  # SQLITE_LOCKED
    10: FaultKind.UNAVAILABLE,  # SQLITE_IOERR
    11: FaultKind.UNAVAILABLE,  # SQLITE_CORRUPT
    14: FaultKind.UNAVAILABLE,  # SQLITE_CANTOPEN
    26: FaultKind.UNAVAILABLE,  # SQLITE_NOTADB
}

#: PostgreSQL's SQLSTATE codes (and, by their first two characters, classes) and what they mean
#: here.
_POSTGRES_FAULTS = {
    "53100": FaultKind.NO_SPACE,  # disk_full
    # read_only_sql_transaction (a hot standby, default_transaction_read_only)
    "25006": FaultKind.READ_ONLY,
    "42501": FaultKind.READ_ONLY,  # insufficient_privilege (a role that may only read)
    "40001": FaultKind.BUSY,  # serialization_failure
    "40P01": FaultKind.BUSY,  # deadlock_detected
    "55P03": FaultKind.BUSY,  # lock_not_available
    "57014": FaultKind.BUSY,  # query_canceled (statement or lock timeout)
    "08": FaultKind.UNAVAILABLE,  # connection exceptions
    "53": FaultKind.UNAVAILABLE,  # insufficient resources (memory, connections)
    "57": FaultKind.UNAVAILABLE,  # operator intervention (shutdown, cannot connect now)
    "58": FaultKind.UNAVAILABLE,  # system errors (I/O)
}

_OS_FAULTS = {
    errno.ENOSPC: FaultKind.NO_SPACE,
    errno.EDQUOT: FaultKind.NO_SPACE,
    errno.EROFS: FaultKind.READ_ONLY,
}


def storage_fault(exc: BaseException) -> StorageFault | None:
    """The storage fault behind `exc` (the exception itself or one it was raised from), or
    None when it is no storage fault (a bug, a constraint violated…)."""
    seen: set[int] = set()
    current: BaseException | None = exc
    while current is not None and id(current) not in seen:
        seen.add(id(current))
        fault = _fault_of(current)
        if fault is not None:
            return fault
        current = current.__cause__ or current.__context__
    return None


def _fault_of(exc: BaseException) -> StorageFault | None:
    if isinstance(exc, sa_exc.DBAPIError) and exc.orig is not None:
        fault = _fault_of(exc.orig)
        if fault is not None:
            return fault
        if (
            exc.connection_invalidated
            or isinstance(exc, (sa_exc.OperationalError, sa_exc.InterfaceError))
            and getattr(exc.orig, "sqlstate", "") is None
        ):
            return StorageFault(FaultKind.UNAVAILABLE, str(exc.orig))  # a server that went away
        return None
    if isinstance(exc, sa_exc.TimeoutError):  # no pooled connection came free in time
        return StorageFault(FaultKind.BUSY, str(exc))
    if isinstance(exc, sa_exc.DisconnectionError):
        return StorageFault(FaultKind.UNAVAILABLE, str(exc))
    if isinstance(exc, sqlite3.Error):
        kind = _SQLITE_FAULTS.get((getattr(exc, "sqlite_errorcode", None) or 0) & 0xFF)
        return StorageFault(kind, str(exc)) if kind else None
    sqlstate = getattr(exc, "sqlstate", None)  # psycopg's errors
    if isinstance(sqlstate, str) and sqlstate:
        kind = _POSTGRES_FAULTS.get(sqlstate) or _POSTGRES_FAULTS.get(sqlstate[:2])
        return StorageFault(kind, str(exc).strip()) if kind else None
    if isinstance(exc, OSError) and exc.errno in _OS_FAULTS:
        return StorageFault(_OS_FAULTS[exc.errno], exc.strerror or str(exc))
    return None
