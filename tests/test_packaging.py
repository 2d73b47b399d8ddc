"""The distribution installs one `viewfinder` package, the Python API with the three folders
as its subpackages, and no generic top-level names; from a wheel, from the editable install
and from the repository's root alike."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


#: Imports that must work wherever `viewfinder` is installed: the Python API, its engine
#: underneath, the command line and the HTTP app.
PROBE = (
    "import viewfinder, viewfinder.service.api.app, viewfinder.service.cli, "
    "viewfinder.storage.catalogue; from viewfinder import open, Index, SearchResult; "
    "print(viewfinder.__file__); print(viewfinder.service.search.visual_index.__name__)"
)
#: The folders of the distribution, and the links `viewfinder/<folder>` to them.
FOLDERS = ("storage", "indexer", "service")


def _probe(cwd: Path, python: str = sys.executable) -> list[str]:
    result = subprocess.run(
        [python, "-c", PROBE], cwd=cwd, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    return result.stdout.split()


def _wheel(tmp_path: Path) -> Path:
    source = tmp_path / "source"  # a copy: setuptools builds in the source tree
    source.mkdir()
    for name in ("pyproject.toml", "README.md", "viewfinder", *FOLDERS):
        if (ROOT / name).is_dir():
            shutil.copytree(
                ROOT / name,
                source / name,
                symlinks=True,
                ignore=shutil.ignore_patterns("__pycache__"),
            )
        else:
            shutil.copyfile(ROOT / name, source / name)
    result = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path), str(source)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    (wheel,) = tmp_path.glob("viewfinder-*.whl")
    return wheel


def test_the_wheel_holds_only_the_viewfinder_package(tmp_path: Path) -> None:
    wheel = _wheel(tmp_path)
    names = zipfile.ZipFile(wheel).namelist()
    assert len(names) == len(set(names))
    tops = {name.split("/")[0] for name in names}
    assert {t for t in tops if not t.endswith(".dist-info")} == {"viewfinder"}
    api = {n for n in names if n.count("/") == 1 and not n.startswith("viewfinder-")}
    assert api == {f"viewfinder/{p.name}" for p in (ROOT / "viewfinder").glob("*.py")}
    assert "viewfinder/__init__.py" in api and "viewfinder/index.py" in api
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
    # Installed from the wheel alone, outside the repository, every import works.
    site = tmp_path / "site"
    with zipfile.ZipFile(wheel) as archive:
        archive.extractall(site)
    probe = f"import sys; sys.path.insert(0, {str(site)!r}); " + PROBE
    result = subprocess.run(
        [sys.executable, "-I", "-c", probe],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == [
        str(site / "viewfinder" / "__init__.py"),
        "viewfinder.service.search.visual_index",
    ]


def test_the_editable_install_and_the_repository_root_import_the_same_package(
    tmp_path: Path,
) -> None:
    outside, at_root = _probe(tmp_path), _probe(ROOT)
    assert (
        outside
        == at_root
        == [
            str(ROOT / "viewfinder" / "__init__.py"),
            "viewfinder.service.search.visual_index",
        ]
    )


def test_the_package_folder_links_to_the_three_folders() -> None:
    for name in FOLDERS:
        link = ROOT / "viewfinder" / name
        assert link.is_symlink() and link.resolve() == (ROOT / name).resolve(), link
        assert os.readlink(link) == f"../{name}"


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


def test_the_docker_build_context_holds_what_the_wheel_is_built_from() -> None:
    rules = (ROOT / "docker" / "Dockerfile.dockerignore").read_text(encoding="utf-8")
    included = {line[1:] for line in rules.splitlines() if line.startswith("!")}
    assert {"pyproject.toml", "README.md", "viewfinder", *FOLDERS} <= included
