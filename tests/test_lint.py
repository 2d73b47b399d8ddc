"""The tree passes `ruff check` and `ruff format --check` with the settings of pyproject.toml."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

#: The repository root: the folder holding pyproject.toml, whose `[tool.ruff]` ruff reads.
ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    "command",
    [("check", "--output-format", "concise", "."), ("format", "--check", ".")],
    ids=["check", "format"],
)
def test_ruff_finds_nothing(command: tuple[str, ...]) -> None:
    assert (ROOT / "pyproject.toml").is_file()
    result = subprocess.run(
        [sys.executable, "-m", "ruff", *command],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    if result.returncode != 0:
        pytest.fail(
            f"ruff {' '.join(command)} ({result.returncode}):\n{result.stdout}{result.stderr}",
            pytrace=False,
        )
