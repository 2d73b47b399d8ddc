"""Fixtures shared by every test suite: the database backends an index can live on, and the
small demo index (`demo_index.py`).

`backend` parametrises a test over SQLite and PostgreSQL; `index_location` gives it a new,
empty index location on that backend (an SQLite file path, or the URL of a new database on
the session's throwaway PostgreSQL server, `postgres_server.py`). `built_index` is the demo
index, built once per test run; `shared_index` the same on each backend (read-only), and
`index_copy` a private copy of it for a test that writes. The PostgreSQL cases are
skipped, with the reason, only when the server's programs or the driver are not installed
(`VIEWFINDER_REQUIRE_POSTGRES=1` makes that an error, as in CI).
"""

from __future__ import annotations

import itertools
import os
import signal
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
from demo_index import BuiltIndex, build_demo_index, copy_index
from postgres_server import (
    REQUIRE_ENV,
    PostgresServer,
    copy_index_rows,
    find_binaries,
    start_server,
)

BACKENDS = ("sqlite", "postgresql")
#: Marks the PostgreSQL cases (`-m postgres` runs only them, `-m "not postgres"` none).
POSTGRES_MARK = "postgres"
_database_names = itertools.count()


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", f"{POSTGRES_MARK}: runs against the throwaway PostgreSQL server"
    )


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Mark the PostgreSQL cases: those of `backend`, or of any fixture parametrised the same
    way; drop the cases that would mix two backends (a test using two such fixtures runs
    once per backend, not once per pair)."""
    mixed = []
    for item in items:
        callspec = getattr(item, "callspec", None)
        if "postgres_server" in getattr(item, "fixturenames", ()):
            item.add_marker(POSTGRES_MARK)  # a PostgreSQL-only test (`postgres_url`…)
        if callspec is None:
            continue
        chosen = {v for v in callspec.params.values() if isinstance(v, str) and v in BACKENDS}
        if len(chosen) > 1:
            mixed.append(item)
        elif chosen == {"postgresql"}:
            item.add_marker(POSTGRES_MARK)
    if mixed:
        config = items[0].config
        config.hook.pytest_deselected(items=mixed)
        items[:] = [item for item in items if item not in mixed]


def pytest_terminal_summary(terminalreporter, exitstatus, config) -> None:  # noqa: ANN001 (pytest's hook)
    """One line saying how many PostgreSQL cases ran, so that a log shows they were not skipped."""
    counts = {}
    for outcome in ("passed", "failed", "error", "skipped"):
        counts[outcome] = sum(
            1
            for report in terminalreporter.stats.get(outcome, [])
            if POSTGRES_MARK in getattr(report, "keywords", {})
            and report.when in (("setup", "call", "teardown") if outcome != "passed" else ("call",))
        )
    if any(counts.values()):
        terminalreporter.write_line(
            "PostgreSQL tests: " + ", ".join(f"{n} {k}" for k, n in counts.items())
        )


def _unavailable(reason: str) -> None:
    if os.environ.get(REQUIRE_ENV) == "1":
        pytest.fail(f"{reason} ({REQUIRE_ENV}=1)", pytrace=False)
    pytest.skip(reason)


@pytest.fixture(scope="session")
def postgres_server() -> Iterator[PostgresServer]:
    """The session's throwaway PostgreSQL server, stopped (and its folder removed) at the end."""
    if find_binaries() is None:
        _unavailable(
            "PostgreSQL is not installed (no initdb/pg_ctl on PATH or in /usr/lib/postgresql/*/bin)"
        )
    try:
        import psycopg  # noqa: F401
    except ImportError:
        _unavailable("the PostgreSQL driver is not installed: pip install -e '.[postgres]'")
    server = start_server()
    previous = _stop_on_sigterm()
    try:
        yield server
    finally:
        server.stop()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _stop_on_sigterm():  # noqa: ANN202 — the previous handler, or None
    """Make SIGTERM (a CI job cancelled, `timeout`) end the run through the fixtures'
    finalizers, so that the server is stopped, instead of killing the process at once."""
    if (
        threading.current_thread() is not threading.main_thread()
        or signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL
    ):
        return None

    def interrupt(signum: int, _frame: object) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    return signal.signal(signal.SIGTERM, interrupt)


@pytest.fixture
def postgres_url(postgres_server: PostgresServer) -> Iterator[str]:
    """The URL of a new, empty database, dropped after the test."""
    name = f"test_{os.getpid()}_{next(_database_names)}"
    url = postgres_server.create_database(name)
    yield url
    postgres_server.drop_database(name)


@pytest.fixture(params=BACKENDS)
def backend(request: pytest.FixtureRequest) -> str:
    """The database backend of the test's index: `sqlite` or `postgresql`."""
    return request.param


@pytest.fixture
def index_location(backend: str, request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """A new, empty index location on `backend`: a file path, or a database URL."""
    if backend == "sqlite":
        return str(tmp_path / "index.sqlite")
    return request.getfixturevalue("postgres_url")


#: Database of the session's PostgreSQL server holding the demo index, never connected to
#: once filled: PostgreSQL copies it (`CREATE DATABASE … TEMPLATE`) for each test that
#: needs a private copy, as fast as a file copy.
DEMO_TEMPLATE = "demo_template"


@pytest.fixture(scope="session")
def built_index(tmp_path_factory: pytest.TempPathFactory) -> BuiltIndex:
    return build_demo_index(tmp_path_factory.mktemp("demo"))


@pytest.fixture(scope="session")
def postgres_demo_template(postgres_server: PostgresServer, built_index: BuiltIndex) -> str:
    """The name of a database holding the demo index (`built_index`, row for row)."""
    copy_index_rows(str(built_index.path), postgres_server.create_database(DEMO_TEMPLATE))
    return DEMO_TEMPLATE


@pytest.fixture(scope="session")
def postgres_demo_index(
    postgres_server: PostgresServer, postgres_demo_template: str
) -> Iterator[str]:
    """URL of a copy of the demo index on PostgreSQL shared by the tests: read-only."""
    yield postgres_server.create_database("demo_shared", template=postgres_demo_template)


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def shared_index(request: pytest.FixtureRequest, built_index: BuiltIndex) -> str:
    """The demo index on each backend, shared by a module's tests: read-only."""
    if request.param == "sqlite":
        return str(built_index.path)
    return request.getfixturevalue("postgres_demo_index")


@pytest.fixture
def index_copy(
    backend: str, built_index: BuiltIndex, tmp_path: Path, request: pytest.FixtureRequest
) -> Iterator[str]:
    """A private, writable copy of the shared index on each backend: a file path, or the
    URL of a new database."""
    if backend == "sqlite":
        yield str(copy_index(built_index.path, tmp_path / "index"))
        return
    server: PostgresServer = request.getfixturevalue("postgres_server")
    template = request.getfixturevalue("postgres_demo_template")
    name = f"copy_{os.getpid()}_{request.node.name}"[:60].translate(str.maketrans("[]-.", "____"))
    yield server.create_database(name, template=template)
    server.drop_database(name)
