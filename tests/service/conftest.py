"""Fixtures of the service tests: an environment without `VIEWFINDER_*` variables (the
demo index's fixtures are in `tests/conftest.py`)."""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest

# Before any test module imports it: its shared assertions report like the tests' own.
pytest.register_assert_rewrite("synthetic_matches")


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
