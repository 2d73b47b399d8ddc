"""A server started before its index exists: alive (`/healthz`), not ready (`/readyz` and
the index's endpoints answer 503 and say how to build it), and ready without a restart once
a build gives the index a vocabulary; on SQLite (no file yet) and on PostgreSQL (an empty
database)."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import httpx
from fastapi.testclient import TestClient
from live_server import running_server
from synthetic_scenes import BUILD_OPTIONS, write_scenes
from typer.testing import CliRunner

from viewfinder.indexer.build import build_folder
from viewfinder.service.api.app import create_app
from viewfinder.service.api.settings import Settings
from viewfinder.service.cli import app
from viewfinder.service.search.visual_index import VisualIndex
from viewfinder.storage.database import masked_url

#: Attempts to open a not-ready index at most this often in these tests, seconds.
RECHECK_SECONDS = 0.2
NUM_SCENES = 5


def _wait_for(condition: Callable[[], bool], timeout: float = 20.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.05)
    return condition()


def _build(location: str, folder: Path) -> list[Path]:
    """A tiny index of synthetic scenes at `location` (vocabulary trained on them)."""
    scenes = write_scenes(folder, range(NUM_SCENES))
    with VisualIndex.create(location) as index:
        summary = build_folder(index, folder, BUILD_OPTIONS, progress=False)
    assert summary.indexed == NUM_SCENES and not summary.failed
    return scenes


def _assert_not_ready_error(response: httpx.Response, location: str) -> None:
    assert response.status_code == 503, response.text
    assert response.headers["content-type"].startswith("application/json")
    assert int(response.headers["retry-after"]) >= 1
    error = response.json()["error"]
    assert error["code"] == "index_not_ready"
    assert error["message"].startswith("the index is not ready: ")
    assert f"viewfinder build IMAGES_DIR --index {masked_url(location)}" in error["message"]
    assert "Traceback" not in response.text


def test_a_missing_index_is_alive_not_ready_then_ready_without_restart(
    index_location: str, tmp_path: Path
) -> None:
    scene = write_scenes(tmp_path / "probe", [0])[0].read_bytes()
    settings = Settings(index=index_location, index_recheck_seconds=RECHECK_SECONDS)
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        assert client.get("/healthz").json() == {"status": "ok"}
        ready = client.get("/readyz")
        assert ready.status_code == 503
        body = ready.json()
        assert body["ready"] is False and "build it first: viewfinder build" in body["reason"]
        assert masked_url(index_location) in body["reason"]
        _assert_not_ready_error(
            client.post("/v1/search", files={"file": ("q.png", scene)}), index_location
        )
        for path in ("/v1/stats", "/v1/images", "/v1/images/scene00.png"):
            _assert_not_ready_error(client.get(path), index_location)
        _assert_not_ready_error(
            client.post("/v1/images", files={"file": ("q.png", scene)}), index_location
        )
        time.sleep(2 * RECHECK_SECONDS)  # checks again: still nothing there
        assert client.get("/readyz").status_code == 503
        if not index_location.startswith("postgresql"):
            assert not Path(index_location).exists(), "checking created the SQLite file"

        # An index with its tables but no vocabulary yet (a build still training): not ready.
        VisualIndex.create(index_location).close()
        assert _wait_for(lambda: "no vocabulary" in (client.get("/readyz").json()["reason"] or ""))
        _assert_not_ready_error(
            client.post("/v1/search", files={"file": ("q.png", scene)}), index_location
        )

        scenes = _build(index_location, tmp_path / "images")
        assert _wait_for(lambda: client.get("/readyz").status_code == 200)
        assert client.get("/readyz").json() == {"ready": True, "reason": None}
        found = client.post("/v1/search", files={"file": ("q.png", scenes[3].read_bytes())})
        assert found.status_code == 200, found.text
        assert found.json()["results"][0]["image_id"] == scenes[3].name
        assert client.get("/v1/stats").json()["images"] == NUM_SCENES
        assert client.get("/healthz").status_code == 200


def test_an_empty_sqlite_file_is_not_opened_and_a_build_can_still_use_it(tmp_path: Path) -> None:
    location = tmp_path / "index.sqlite"
    location.touch()  # e.g. made by a volume mount before any build
    settings = Settings(index=str(location), index_recheck_seconds=RECHECK_SECONDS)
    with TestClient(create_app(settings)) as client:
        body = client.get("/readyz").json()
        assert body["ready"] is False and "is empty" in body["reason"]
        assert location.stat().st_size == 0
        scenes = _build(str(location), tmp_path / "images")
        assert _wait_for(lambda: client.get("/readyz").status_code == 200)
        found = client.post("/v1/search", files={"file": ("q.png", scenes[1].read_bytes())})
        assert found.status_code == 200 and found.json()["results"][0]["image_id"] == scenes[1].name


def test_an_index_with_a_vocabulary_is_ready_at_once(tmp_path: Path) -> None:
    location = str(tmp_path / "index.sqlite")
    _build(location, tmp_path / "images")
    with TestClient(create_app(Settings(index=location))) as client:
        assert client.get("/readyz").json() == {"ready": True, "reason": None}
        assert client.get("/v1/stats").json()["images"] == NUM_SCENES


def test_the_build_command_shown_can_be_configured(tmp_path: Path) -> None:
    command = "docker compose -f docker/compose.yaml run --rm build-index"
    settings = Settings(index=str(tmp_path / "absent.sqlite"), build_command=command)
    with TestClient(create_app(settings)) as client:
        assert client.get("/readyz").json()["reason"].endswith(f"build it first: {command}")
        message = client.get("/v1/stats").json()["error"]["message"]
        assert message.endswith(f"build it first: {command}")


def test_viewfinder_serve_on_a_missing_index_stays_up_until_a_build_makes_it_ready(
    tmp_path: Path,
) -> None:
    """The real command in its own process: it must not exit (a container would restart it
    forever), and it picks up the index another process builds."""
    location = tmp_path / "data" / "index.sqlite"
    with (
        running_server(
            location, env={"VIEWFINDER_INDEX_RECHECK_SECONDS": "0.5"}, timeout=120
        ) as server,
        server.client() as client,
    ):
        ready = client.get("/readyz")
        assert ready.status_code == 503 and ready.json()["ready"] is False
        assert f"viewfinder build IMAGES_DIR --index {location}" in ready.json()["reason"]
        time.sleep(1.0)
        assert server.process.poll() is None, server.output()
        assert client.get("/healthz").status_code == 200
        search = client.post("/v1/search", files={"file": ("q.png", b"\x89PNG")})
        assert search.status_code == 503 and search.json()["error"]["code"] == "index_not_ready"
        assert not location.exists()
        output = server.output()
        assert (
            f"viewfinder build IMAGES_DIR --index {location}" in output
            and "Traceback" not in output
        )

        scenes = _build(str(location), tmp_path / "images")
        assert _wait_for(lambda: client.get("/readyz").status_code == 200), client.get(
            "/readyz"
        ).text
        found = client.post("/v1/search", files={"file": ("q.png", scenes[2].read_bytes())})
        assert found.status_code == 200 and found.json()["results"][0]["image_id"] == scenes[2].name
        assert server.process.poll() is None and "Traceback" not in server.output()


def test_serve_refuses_what_no_build_can_fix(tmp_path: Path, isolated_environment: None) -> None:
    """A file that is not an index is an error at once (exit 2), not a server waiting forever."""
    location = tmp_path / "notes.sqlite"
    location.write_bytes(b"not a database, and not empty" * 100)
    result = CliRunner().invoke(app, ["serve", "--index", str(location)])
    assert result.exit_code == 2, result.output
    assert "error:" in result.output and "is not a Viewfinder index" in result.output
    assert "Traceback" not in result.output
