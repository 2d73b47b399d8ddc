"""Fixtures of the service tests: the small demo index, built once per test run, private
copies of it for tests that write, and an environment without `VIEWFINDER_*` variables."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

pytest.register_assert_rewrite("synthetic_matches")  # its shared assertions report like the tests' own

from demo_index import BuiltIndex, build_demo_index, copy_index


@pytest.fixture(scope="session")
def built_index(tmp_path_factory: pytest.TempPathFactory) -> BuiltIndex:
    return build_demo_index(tmp_path_factory.mktemp("demo"))


@pytest.fixture
def index_copy(built_index: BuiltIndex, tmp_path: Path) -> Path:
    """A private, writable copy of the shared index."""
    return copy_index(built_index.path, tmp_path / "index")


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
