"""Fixtures of the service tests: the small demo index, built once per test run, private
copies of it for tests that write (on each backend), and an environment without
`VIEWFINDER_*` variables."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest
from demo_index import BuiltIndex, build_demo_index, copy_index
from postgres_server import PostgresServer, copy_index_rows

# Before any test module imports it: its shared assertions report like the tests' own.
pytest.register_assert_rewrite("synthetic_matches")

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


@pytest.fixture
def isolated_environment() -> Iterator[None]:
    """No `VIEWFINDER_*` variables during the test, and the environment restored after it
    (the `serve` and `demo` commands export their flags for uvicorn's worker processes)."""
    saved = dict(os.environ)
    for name in [n for n in os.environ if n.startswith("VIEWFINDER_")]:
        del os.environ[name]
    try:
        yield
    finally:
        os.environ.clear()
        os.environ.update(saved)
