"""The dependency directions viewfinder (the Python API) → service → indexer → storage,
cli → api | evaluation → search, and no storage in the pure algorithms, checked by
import-linter with the contracts in pyproject.toml ([tool.importlinter])."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: The folders that are the subpackages of `viewfinder`.
FOLDERS = ("storage", "indexer", "service")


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


@pytest.mark.parametrize(
    ("planted", "imported"),
    [
        ("storage/upward.py", "viewfinder.service.search.query"),
        ("service/search/upward.py", "viewfinder.index"),
    ],
    ids=["storage imports service", "service imports the python api"],
)
def test_the_check_catches_an_upward_import(tmp_path: Path, planted: str, imported: str) -> None:
    """Guard against a vacuous pass: in a copy of the package where a lower layer imports
    a higher one, the same command fails, naming the offending module.

    The copy is laid out as installed, `viewfinder/` with the Python API's modules and
    `viewfinder/{storage,indexer,service}` (copies, not links). lint-imports puts its
    working folder first on `sys.path`, so run there it analyses the copy; the assertions
    below check that it did: the planted module exists nowhere else.
    """
    command = _lint_imports()
    if command is None:
        pytest.skip("import-linter (lint-imports) is not installed")
    package = tmp_path / "viewfinder"
    shutil.copytree(
        ROOT / "viewfinder",
        package,
        ignore=shutil.ignore_patterns("__pycache__", *FOLDERS),
    )
    for folder in FOLDERS:
        shutil.copytree(
            ROOT / folder, package / folder, ignore=shutil.ignore_patterns("__pycache__", "static")
        )
    assert (package / "__init__.py").is_file()
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    (package / planted).write_text(f"import {imported}  # noqa: F401\n")
    module = "viewfinder." + planted.removesuffix(".py").replace("/", ".")
    result = subprocess.run(
        [command, "--no-cache"], cwd=tmp_path, capture_output=True, text=True, timeout=120
    )
    assert result.returncode != 0, result.stdout + result.stderr
    assert "python api -> service -> indexer -> storage BROKEN" in result.stdout, result.stdout
    assert f"{module} -> {imported}" in result.stdout, result.stdout
    # Only the planted import breaks anything: the other contracts still hold in the copy.
    assert "Contracts: 2 kept, 1 broken." in result.stdout, result.stdout
