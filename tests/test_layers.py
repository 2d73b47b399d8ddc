"""The dependency directions service → indexer → storage, cli → api | evaluation → search,
and no storage in the pure algorithms, checked by import-linter with the contracts in
pyproject.toml ([tool.importlinter])."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _lint_imports() -> str | None:
    beside_python = Path(sys.executable).parent / "lint-imports"
    if beside_python.exists():
        return str(beside_python)
    return shutil.which("lint-imports")


def test_layers_contract_is_kept():
    command = _lint_imports()
    if command is None:
        pytest.skip("import-linter (lint-imports) is not installed")
    result = subprocess.run(
        [command, "--no-cache"], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "broken" in result.stdout and "0 broken" in result.stdout


def test_the_check_catches_an_upward_import(tmp_path):
    """Guard against a vacuous pass: in a copy of the packages where storage imports
    service, the same command fails, naming the offending module.

    The copy is laid out as installed, `viewfinder/{storage,indexer,service}` under a
    namespace folder `viewfinder` (no `__init__.py`). grimp locates each root package with
    `importlib.util.find_spec`; the editable install's finder (which maps `viewfinder.*` to
    this repository) is appended to `sys.meta_path`, after the path-based finder, so with the
    copy first on `PYTHONPATH` the `viewfinder` namespace starts with the copy's folder and
    `viewfinder.storage` resolves there. The assertions below check that it is indeed the
    copy that was analysed: `viewfinder.storage.upward` exists nowhere else.
    """
    command = _lint_imports()
    if command is None:
        pytest.skip("import-linter (lint-imports) is not installed")
    namespace = tmp_path / "viewfinder"
    for package in ("storage", "indexer", "service"):
        shutil.copytree(
            ROOT / package,
            namespace / package,
            ignore=shutil.ignore_patterns("__pycache__", "static"),
        )
    assert not (namespace / "__init__.py").exists()
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    (namespace / "storage" / "upward.py").write_text(
        "import viewfinder.service.search.query  # noqa: F401\n"
    )
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    result = subprocess.run(
        [command, "--no-cache"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120
    )
    assert result.returncode != 0, result.stdout + result.stderr
    assert "service -> indexer -> storage BROKEN" in result.stdout, result.stdout
    assert "viewfinder.storage.upward -> viewfinder.service.search.query" in result.stdout, (
        result.stdout
    )
    # Only the planted import breaks anything: the other contracts still hold in the copy.
    assert "Contracts: 2 kept, 1 broken." in result.stdout, result.stdout
