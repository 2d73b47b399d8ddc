"""Fixtures shared by every test suite: the database backends an index can live on.

`backend` parametrises a test over SQLite and PostgreSQL; `index_location` gives it a new,
empty index location on that backend (an SQLite file path, or the URL of a new database on
the session's throwaway PostgreSQL server, `postgres_server.py`). The PostgreSQL cases are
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
from postgres_server import REQUIRE_ENV, PostgresServer, find_binaries, start_server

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
