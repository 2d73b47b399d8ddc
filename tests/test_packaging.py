"""The distribution installs one `viewfinder` namespace and no generic top-level names."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_wheel_holds_only_the_viewfinder_namespace(tmp_path: Path) -> None:
    source = tmp_path / "source"  # a copy: setuptools builds in the source tree
    source.mkdir()
    for name in ("pyproject.toml", "README.md", "storage", "indexer", "service"):
        copy = shutil.copytree if (ROOT / name).is_dir() else shutil.copyfile
        copy(
            ROOT / name,
            source / name,
            **({"ignore": shutil.ignore_patterns("__pycache__")} if (ROOT / name).is_dir() else {}),
        )
    result = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path), str(source)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    (wheel,) = tmp_path.glob("viewfinder-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    tops = {name.split("/")[0] for name in names}
    assert {t for t in tops if not t.endswith(".dist-info")} == {"viewfinder"}
    for package in (
        "storage",
        "indexer",
        "service",
        "service/search",
        "service/api",
        "service/evaluation",
        "service/cli",
    ):
        assert f"viewfinder/{package}/__init__.py" in names
    assert "viewfinder/service/api/static/index.html" in names
    entry_points = next(n for n in names if n.endswith("entry_points.txt"))
    assert (
        "viewfinder = viewfinder.service.cli:app"
        in zipfile.ZipFile(wheel).read(entry_points).decode()
    )


def test_the_generic_names_are_not_importable_from_outside_the_repository(tmp_path: Path) -> None:
    probe = (
        "import importlib.util as u; "
        "print([n for n in ('service', 'indexer', 'storage') if u.find_spec(n)])"
    )
    result = subprocess.run(
        [sys.executable, "-c", probe], cwd=tmp_path, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"
    result = subprocess.run(
        [sys.executable, "-c", "import viewfinder.service.api.app"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
