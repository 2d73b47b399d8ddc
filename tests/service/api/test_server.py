"""The real server: `viewfinder serve` (uvicorn) in a subprocess, spoken to over HTTP."""

from __future__ import annotations

import threading
from pathlib import Path

import httpx
from demo_index import BuiltIndex
from live_server import running_server
from upload_corpus import corpus


def _search(client: httpx.Client, data: bytes, **params: str | int) -> list[dict]:
    response = client.post("/v1/search", params=params, files={"file": ("q.jpg", data)})
    assert response.status_code == 200, response.text
    return response.json()["results"]


def _ids(results: list[dict]) -> list[str]:
    return [r["image_id"] for r in results]


def test_add_search_restart_delete(index_copy: Path, built_index: BuiltIndex) -> None:
    queries = {q.image_id: q for q in built_index.collection.queries}
    photo = queries["rocket.jpg"].path.read_bytes()
    other = queries["coins.jpg"].path.read_bytes()
    with running_server(index_copy) as server, server.client() as client:
        assert _ids(_search(client, other))[0] == "coins.jpg"
        added = client.post(
            "/v1/images",
            files={"file": ("r.jpg", photo)},
            data={"image_id": "added/rocket", "metadata": '{"by": "test"}'},
        )
        assert added.status_code == 201, added.text
        assert _ids(_search(client, photo))[:2] == ["added/rocket", "rocket.jpg"]
    # No explicit save: a new process on the same file finds it.
    with running_server(index_copy) as server, server.client() as client:
        results = _search(client, photo)
        assert results[0]["image_id"] == "added/rocket" and results[0]["metadata"] == {"by": "test"}
        assert client.delete("/v1/images/added/rocket").status_code == 204
        assert "added/rocket" not in _ids(_search(client, photo, top_k=100))
        assert "added/rocket" not in _ids(_search(client, photo, top_k=100, verify="none"))
        assert client.get("/v1/images/added/rocket").status_code == 404
        assert client.get("/v1/stats").json()["images"] == len(queries)
    with running_server(index_copy) as server, server.client() as client:
        assert "added/rocket" not in _ids(_search(client, photo, top_k=100, verify="none"))


def test_bad_uploads_never_get_a_5xx(index_copy: Path, built_index: BuiltIndex) -> None:
    photo = built_index.collection.images_dir / "coffee.jpg"
    with running_server(index_copy) as server, server.client() as client:
        for name, data in corpus(photo).items():
            for path in ("/v1/search", "/v1/images"):
                response = client.post(path, files={"file": (name, data)})
                assert response.status_code < 500, (name, path, response.text)
                assert response.headers["content-type"].startswith("application/json"), (name, path)
                if response.status_code >= 400:
                    assert set(response.json()["error"]) == {"code", "message"}
        assert client.get("/healthz").json() == {"status": "ok"}
        query = next(q for q in built_index.collection.queries if q.image_id == "camera.jpg")
        assert _ids(_search(client, query.path.read_bytes()))[0] == "camera.jpg"
        assert "Traceback" not in server.output()


def test_workers_see_every_write_at_their_next_request(
    index_copy: Path, built_index: BuiltIndex
) -> None:
    """Two worker processes on one index: searches run while images are added, and
    every request after a write's response sees it, whichever worker answers."""
    queries = {q.image_id: q for q in built_index.collection.queries}
    photo = queries["moon.jpg"].path.read_bytes()
    background = queries["camera.jpg"].path.read_bytes()
    errors: list[str] = []
    stop = threading.Event()

    def search_meanwhile(url: str) -> None:
        with httpx.Client(base_url=url, timeout=30.0) as client:
            while not stop.is_set():
                response = client.post("/v1/search", files={"file": ("q.jpg", background)})
                if (
                    response.status_code != 200
                    or response.json()["results"][0]["image_id"] != "camera.jpg"
                ):
                    errors.append(response.text)

    # New connections for each request, so that the workers share them.
    no_keepalive = httpx.Limits(max_keepalive_connections=0)
    with (
        running_server(index_copy, workers=2) as server,
        server.client(limits=no_keepalive) as client,
    ):
        thread = threading.Thread(target=search_meanwhile, args=(server.url,))
        thread.start()
        try:
            for i in range(2):
                added = client.post(
                    "/v1/images", files={"file": ("m.jpg", photo)}, data={"image_id": f"moon-{i}"}
                )
                assert added.status_code == 201, added.text
                for _ in range(2):
                    assert f"moon-{i}" in _ids(_search(client, photo, top_k=20))
            for i in range(2):
                assert client.delete(f"/v1/images/moon-{i}").status_code == 204
                for _ in range(2):
                    assert f"moon-{i}" not in _ids(_search(client, photo, top_k=20, verify="none"))
        finally:
            stop.set()
            thread.join()
        assert not errors
        assert client.get("/v1/stats").json()["images"] == len(queries)
