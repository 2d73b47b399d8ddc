"""The dependency direction service → indexer → storage, checked by import-linter with the
contract in pyproject.toml ([tool.importlinter])."""

from __future__ import annotations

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
    result = subprocess.run([command, "--no-cache"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "broken" in result.stdout and "0 broken" in result.stdout


def test_the_check_catches_an_upward_import(tmp_path):
    """Guard against a vacuous pass: in a copy of the packages where storage imports
    service, the same command fails."""
    command = _lint_imports()
    if command is None:
        pytest.skip("import-linter (lint-imports) is not installed")
    for package in ("storage", "indexer", "service"):
        shutil.copytree(ROOT / package, tmp_path / package, ignore=shutil.ignore_patterns("__pycache__", "static"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    (tmp_path / "storage" / "upward.py").write_text("import service.search  # noqa: F401\n")
    result = subprocess.run([command, "--no-cache"], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert result.returncode != 0, result.stdout
    assert "BROKEN" in result.stdout and "storage.upward -> service.search" in result.stdout, result.stdout
