"""A throwaway PostgreSQL server for the tests: `initdb` and `pg_ctl` in a temporary folder,
listening on a free loopback port, with password authentication (so every URL the tests
use carries a password that must never be printed).

PostgreSQL refuses to run as root; when the tests run as root (as in CI), the server's
programs run as an unprivileged account (`postgres`, which Debian's package creates, or
`nobody`) through `setpriv`, and the folder is handed to that account.
"""

from __future__ import annotations

import glob
import os
import pwd
import secrets
import shutil
import socket
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

#: The role the tests connect as.
USER = "viewfinder"
#: Set to 1 (as CI does) to make a missing server an error instead of a skip.
REQUIRE_ENV = "VIEWFINDER_REQUIRE_POSTGRES"
#: Settings of a server whose data may be lost: no fsync, more connections than the default
#: (every test engine keeps a small pool), no background noise.
SERVER_SETTINGS = {
    "fsync": "off",
    "synchronous_commit": "off",
    "full_page_writes": "off",
    "max_connections": "300",
    "shared_buffers": "64MB",
    "autovacuum": "off",
    "log_min_messages": "warning",
    "timezone": "UTC",
}


def find_binaries() -> Path | None:
    """The folder holding `initdb`, `pg_ctl` and `postgres`: on PATH, else the newest of
    Debian's `/usr/lib/postgresql/*/bin`; None when there is none."""
    on_path = shutil.which("pg_ctl")
    candidates = [Path(os.path.realpath(on_path)).parent] if on_path else []
    candidates += sorted(
        (Path(p) for p in glob.glob("/usr/lib/postgresql/*/bin")),
        key=lambda p: _version_key(p.parent.name),
        reverse=True,
    )
    for folder in candidates:
        if all(
            (folder / name).is_file() and os.access(folder / name, os.X_OK)
            for name in ("initdb", "pg_ctl", "postgres")
        ):
            return folder
    return None


def _version_key(name: str) -> tuple[int, ...]:
    return tuple(int(p) for p in name.split(".") if p.isdigit())


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _server_account() -> tuple[int, int] | None:
    """`(uid, gid)` to run the server as when this process is root, else None (run as we are)."""
    if os.geteuid() != 0:
        return None
    for name in ("postgres", "nobody"):
        try:
            entry = pwd.getpwnam(name)
        except KeyError:
            continue
        return entry.pw_uid, entry.pw_gid
    raise RuntimeError(
        "running as root and no unprivileged account (postgres, nobody) to run PostgreSQL as"
    )


@dataclass
class PostgresServer:
    """A running throwaway server; `stop()` ends it and removes its folder."""

    binaries: Path
    folder: Path
    port: int
    password: str
    account: tuple[int, int] | None

    @property
    def data(self) -> Path:
        return self.folder / "data"

    def url(self, database: str = "postgres") -> str:
        """SQLAlchemy URL of `database` (psycopg 3 driver), password included."""
        return f"postgresql+psycopg://{USER}:{self.password}@127.0.0.1:{self.port}/{database}"

    def _run(self, *args: str) -> subprocess.CompletedProcess:
        command = [str(self.binaries / args[0]), *args[1:]]
        if self.account is not None:
            uid, gid = self.account
            command = [
                "setpriv",
                f"--reuid={uid}",
                f"--regid={gid}",
                "--clear-groups",
                "--",
                *command,
            ]
        return subprocess.run(
            command,
            capture_output=True,
            text=True,
            timeout=120,
            cwd=self.folder,
            env={**os.environ, "LC_ALL": "C"},
        )

    def _check(self, result: subprocess.CompletedProcess, what: str) -> None:
        if result.returncode != 0:
            log = self.folder / "server.log"
            tail = log.read_text(errors="replace")[-2000:] if log.exists() else ""
            raise RuntimeError(
                f"{what} failed ({result.returncode}): {result.stderr or result.stdout}\n{tail}"
            )

    def start(self) -> None:
        password_file = self.folder / "password"
        password_file.write_text(self.password + "\n")
        if self.account is not None:
            for path in (self.folder, password_file):
                os.chown(path, *self.account)
        self._check(
            self._run(
                "initdb",
                "-D",
                str(self.data),
                "-U",
                USER,
                f"--pwfile={password_file}",
                "--auth=scram-sha-256",
                "--encoding=UTF8",
                "--locale=C",
                "--no-sync",
            ),
            "initdb",
        )
        password_file.unlink()
        for attempt in range(3):  # another program may take the free port before the server does
            options = " ".join(
                f"-c {key}={value}"
                for key, value in {
                    **SERVER_SETTINGS,
                    "listen_addresses": "127.0.0.1",
                    "port": str(self.port),
                    "unix_socket_directories": str(self.folder),
                }.items()
            )
            result = self._run(
                "pg_ctl",
                "start",
                "-w",
                "-t",
                "60",
                "-D",
                str(self.data),
                "-l",
                str(self.folder / "server.log"),
                "-o",
                options,
            )
            if result.returncode == 0 or attempt == 2:
                break
            self.port = _free_port()
        self._check(result, "pg_ctl start")

    def stop(self) -> None:
        try:
            if (self.data / "postmaster.pid").exists():
                self._run(
                    "pg_ctl", "stop", "-D", str(self.data), "-m", "immediate", "-w", "-t", "60"
                )
        finally:
            shutil.rmtree(self.folder, ignore_errors=True)

    # -- databases ----------------------------------------------------------------------
    def _admin(self):  # noqa: ANN202 — a psycopg connection
        import psycopg

        return psycopg.connect(
            host="127.0.0.1",
            port=self.port,
            user=USER,
            password=self.password,
            dbname="postgres",
            autocommit=True,
        )

    def create_database(self, name: str, template: str | None = None) -> str:
        """Create the database `name`, empty or a copy of the database `template` (which
        nobody may be connected to); → its URL."""
        with self._admin() as conn:
            conn.execute(
                f'CREATE DATABASE "{name}"' + (f' TEMPLATE "{template}"' if template else "")
            )
        return self.url(name)

    def drop_database(self, name: str) -> None:
        """Drop `name`, ending the connections still open on it."""
        with self._admin() as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def start_server() -> PostgresServer:
    """Start a server in a new temporary folder (raises when the binaries are missing)."""
    binaries = find_binaries()
    if binaries is None:
        raise FileNotFoundError("PostgreSQL's initdb and pg_ctl are not installed")
    account = _server_account()
    folder = Path(tempfile.mkdtemp(prefix="viewfinder-pg-"))
    server = PostgresServer(binaries, folder, _free_port(), secrets.token_urlsafe(12), account)
    try:
        server.start()
    except BaseException:
        server.stop()
        raise
    return server


def copy_index_rows(source: str, target: str) -> None:
    """Copy every row of the index at `source` (any location) into the empty database
    `target` (a URL), keeping the pks, and move PostgreSQL's pk sequences past them: the
    copy is the same index, as a file copy is for SQLite."""
    from sqlalchemy import func, insert, select, text

    from viewfinder.storage.database import open_engine
    from viewfinder.storage.schema import metadata

    source_engine, target_engine = open_engine(source, create=False), open_engine(target)
    try:
        with source_engine.connect() as read, target_engine.begin() as write:
            for table in metadata.sorted_tables:
                rows = [dict(r._mapping) for r in read.execute(select(table))]
                if rows:
                    write.execute(insert(table), rows)
                for column in table.primary_key.columns:
                    if column.autoincrement is True and write.dialect.name == "postgresql":
                        top = write.execute(select(func.max(column))).scalar()
                        if top is not None:
                            write.execute(
                                text("SELECT setval(pg_get_serial_sequence(:t, :c), :v)"),
                                {"t": table.name, "c": column.name, "v": top},
                            )
    finally:
        source_engine.dispose()
        target_engine.dispose()
