"""Settings from `VIEWFINDER_*` variables and from `viewfinder serve` flags."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from demo_index import BuiltIndex
from fastapi.testclient import TestClient
from pydantic import ValidationError
from typer.testing import CliRunner

from viewfinder.indexer.decode import DecodeOptions
from viewfinder.service.api.app import create_app, input_limits
from viewfinder.service.api.search_params import SearchParams
from viewfinder.service.api.settings import Settings
from viewfinder.service.cli import app
from viewfinder.service.cli import serve as serve_cli
from viewfinder.service.search.query import SearchOptions


@pytest.fixture(autouse=True)
def _environment(isolated_environment: None) -> None:
    """Every test here starts without VIEWFINDER_* variables and leaves none behind."""


def test_defaults_come_from_the_engine_options() -> None:
    settings = Settings()
    assert (settings.host, settings.port, settings.workers) == ("127.0.0.1", 8000, 1)
    assert settings.max_pixels == DecodeOptions().max_pixels
    assert settings.shortlist == SearchOptions().shortlist
    assert settings.fallback == SearchOptions().preverify.fallback
    assert settings.key_list == () and not settings.auth_enabled and settings.public_search
    assert input_limits(settings).max_pixels == settings.max_pixels


def test_environment_variables(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("VIEWFINDER_INDEX", "/data/index.sqlite")
    monkeypatch.setenv("VIEWFINDER_PORT", "9001")
    monkeypatch.setenv("VIEWFINDER_API_KEYS", " one, two ,,three ")
    monkeypatch.setenv("VIEWFINDER_PUBLIC_SEARCH", "false")
    monkeypatch.setenv("VIEWFINDER_MAX_UPLOAD_BYTES", "1000")
    monkeypatch.setenv("VIEWFINDER_MAX_PIXELS", "5000000")
    settings = Settings()
    assert settings.index == "/data/index.sqlite" and settings.port == 9001
    assert settings.key_list == ("one", "two", "three") and settings.auth_enabled
    assert settings.public_search is False
    assert settings.max_upload_bytes == 1000
    assert input_limits(settings).max_pixels == 5_000_000


@pytest.mark.parametrize(
    "name, value",
    [
        ("VIEWFINDER_PORT", "eighty"),
        ("VIEWFINDER_PORT", "70000"),
        ("VIEWFINDER_WORKERS", "0"),
        ("VIEWFINDER_MAX_UPLOAD_BYTES", "-1"),
        ("VIEWFINDER_PUBLIC_SEARCH", "perhaps"),
        ("VIEWFINDER_FALLBACK", "-1"),
    ],
)
def test_invalid_values_are_refused(monkeypatch: pytest.MonkeyPatch, name: str, value: str) -> None:
    monkeypatch.setenv(name, value)
    with pytest.raises(ValidationError):
        Settings()


def test_flags_override_the_environment_and_reach_worker_processes(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("VIEWFINDER_PORT", "9001")
    monkeypatch.setenv("VIEWFINDER_HOST", "0.0.0.0")
    settings = serve_cli.settings_from_flags(index="x.sqlite", host=None, port=8123, workers=None)
    assert (settings.index, settings.host, settings.port, settings.workers) == (
        "x.sqlite",
        "0.0.0.0",
        8123,
        1,
    )
    # Worker processes build their settings from the environment: they must agree.
    assert Settings() == settings


def test_serve_command(
    monkeypatch: pytest.MonkeyPatch, built_index: BuiltIndex, tmp_path: Path
) -> None:
    served: list[Settings] = []
    monkeypatch.setattr(serve_cli, "run_server", served.append)
    monkeypatch.setenv("VIEWFINDER_API_KEYS", "k")
    result = CliRunner().invoke(
        app, ["serve", "--index", str(built_index.path), "--port", "8555", "--workers", "2"]
    )
    assert result.exit_code == 0, result.output
    assert (
        served[0].index == str(built_index.path)
        and served[0].port == 8555
        and served[0].workers == 2
    )
    assert served[0].key_list == ("k",)
    # No index yet: the server starts anyway (not ready until a build), saying how to build it.
    missing = CliRunner().invoke(app, ["serve", "--index", str(tmp_path / "absent.sqlite")])
    assert missing.exit_code == 0 and served[1].index == str(tmp_path / "absent.sqlite"), (
        missing.output
    )
    assert f"viewfinder build IMAGES_DIR --index {tmp_path / 'absent.sqlite'}" in missing.output
    monkeypatch.delenv("VIEWFINDER_INDEX")
    unset = CliRunner().invoke(app, ["serve"])
    assert unset.exit_code == 2 and "no index given" in unset.output


def test_the_settings_never_show_the_index_password_or_the_keys() -> None:
    settings = Settings(index="postgresql+psycopg://vf:hunter2@db/vf", api_keys="k3y-one,k3y-two")
    for text in (repr(settings), str(settings)):
        assert "hunter2" not in text and "k3y" not in text
    assert settings.index.endswith("@db/vf") and settings.key_list == ("k3y-one", "k3y-two")


def test_the_fallback_setting_reaches_the_search_options(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("VIEWFINDER_FALLBACK", "0")
    settings = Settings()
    assert settings.fallback == 0
    options = SearchParams().options(shortlist=settings.shortlist, fallback=settings.fallback)
    assert options.preverify.fallback == 0
    assert options.preverify.candidates == SearchOptions().preverify.candidates
    assert SearchParams().options().preverify == SearchOptions().preverify


@pytest.mark.parametrize("variable, resident", [(None, True), ("false", False)])
def test_a_server_ranks_from_the_inverted_file_in_memory_unless_told_not_to(
    monkeypatch: pytest.MonkeyPatch, built_index: BuiltIndex, variable: str | None, resident: bool
) -> None:
    """On SQLite too: the default holds the postings in memory, loaded in the background
    once the index is ready, before any search; `VIEWFINDER_RESIDENT_POSTINGS=false` reads
    them from the index at every search."""
    if variable is not None:
        monkeypatch.setenv("VIEWFINDER_RESIDENT_POSTINGS", variable)
    photo = next(iter(sorted(built_index.collection.queries_dir.glob("*.jpg")))).read_bytes()
    with TestClient(create_app(Settings(index=str(built_index.path)))) as client:
        index = client.app.state.gate.index()
        assert index.resident_postings is resident
        deadline = time.monotonic() + 30.0
        while resident and not index._postings_history and time.monotonic() < deadline:
            time.sleep(0.05)  # the load runs on its own thread
        assert bool(index._postings_history) is resident  # no search has run yet
        response = client.post("/v1/search", files={"file": ("q.jpg", photo, "image/jpeg")})
        assert response.status_code == 200 and response.json()["results"]
        assert bool(index._postings_history) is resident  # what the search ranked from
