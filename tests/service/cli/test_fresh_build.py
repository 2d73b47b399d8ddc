"""A fresh build from the command line: its summary names the index as it was given, and
the index reads prepared (the same figures from `stats` and `GET /v1/stats`) until the
next add; `export` and the HTTP API write `added_at` alike."""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from synthetic_scenes import write_scenes
from typer.testing import CliRunner, Result

from viewfinder.service.api.app import create_app
from viewfinder.service.api.settings import Settings
from viewfinder.service.cli import app
from viewfinder.storage.database import masked_url

BUILD_FLAGS = ["--branching", "4", "--depth", "3", "--workers", "1", "--quiet"]
#: The figures of `stats` that say how far the index is from its last prepare.
STATE = ("generation", "prepared_generation", "added_since_prepare", "deleted_since_prepare")


def _run(*args: str | Path) -> Result:
    return CliRunner().invoke(app, [str(a) for a in args], terminal_width=200)


@contextmanager
def _http(location: str) -> Iterator[TestClient]:
    with TestClient(create_app(Settings(index=location))) as client:
        yield client


def _state(figures: dict[str, Any]) -> dict[str, Any]:
    return {key: figures[key] for key in STATE}


@pytest.fixture
def built(
    backend: str,
    index_location: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    isolated_environment: None,
) -> tuple[str, Result]:
    """`viewfinder build images --index LOCATION` of six scenes, run in `tmp_path`: the
    location as given (a relative file name on SQLite) and the build's result."""
    write_scenes(tmp_path / "images", range(6))
    monkeypatch.chdir(tmp_path)
    location = "covers.sqlite" if backend == "sqlite" else index_location
    result = _run("build", "images", "--index", location, *BUILD_FLAGS)
    assert result.exit_code == 0, result.output
    return location, result


def test_the_build_summary_names_the_index_as_given(built: tuple[str, Result]) -> None:
    location, result = built
    last = result.stdout.splitlines()[-1]
    assert last.startswith(f"index: {masked_url(location)}: 6 images, "), last
    if "://" not in location:
        assert last.startswith("index: covers.sqlite: ")


def test_a_fresh_build_reads_prepared_until_the_next_add(
    built: tuple[str, Result], tmp_path: Path
) -> None:
    location, _ = built
    cli = json.loads(_run("stats", "--json", "--index", location).stdout)
    assert cli["generation"] == cli["prepared_generation"]
    assert cli["added_since_prepare"] == cli["deleted_since_prepare"] == 0
    readable = dict(
        line.split(": ", 1) for line in _run("stats", "--index", location).stdout.splitlines()
    )
    assert readable["write generation"].strip() == readable["prepared at generation"].strip()
    with _http(location) as client:
        assert _state(client.get("/v1/stats").json()) == _state(cli)

        photo = tmp_path / "images" / "scene02.png"
        added = _run("add", photo, "--id", "again", "--index", location)
        assert added.exit_code == 0, added.output
        after = json.loads(_run("stats", "--json", "--index", location).stdout)
        assert after["generation"] > after["prepared_generation"] == cli["prepared_generation"]
        assert after["added_since_prepare"] == 1
        assert _state(client.get("/v1/stats").json()) == _state(after)

        assert _run("prepare", "--index", location).exit_code == 0
        prepared = client.get("/v1/stats").json()
        assert prepared["generation"] == prepared["prepared_generation"] > cli["generation"]


def test_export_and_the_http_api_write_added_at_alike(built: tuple[str, Result]) -> None:
    location, _ = built
    exported = _run("export", "--index", location, "--out", "-")
    assert exported.exit_code == 0, exported.output
    lines = [json.loads(line) for line in exported.stdout.splitlines()]
    assert len(lines) == 6
    with _http(location) as client:
        for line in lines:
            record = client.get(f"/v1/images/{line['image_id']}").json()
            assert line["added_at"] == record["added_at"]
            assert line["added_at"].endswith("Z") and "+" not in line["added_at"]
