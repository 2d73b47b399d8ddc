"""The HTTP API through FastAPI's TestClient: every endpoint and its error paths."""

from __future__ import annotations

import inspect
import io
import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from demo_index import BuiltIndex
from fastapi.testclient import TestClient
from PIL import Image
from upload_corpus import corpus

from viewfinder.service.api import routes as api
from viewfinder.service.api.app import create_app
from viewfinder.service.api.settings import Settings
from viewfinder.service.evaluation.demo_collection import DemoQuery

KEY = "s3cret-key"


@contextmanager
def app_client(
    index: Path, raise_server_exceptions: bool = True, **settings: Any
) -> Iterator[TestClient]:
    app = create_app(Settings(index=str(index), **settings))
    with TestClient(app, raise_server_exceptions=raise_server_exceptions) as client:
        yield client


@pytest.fixture(scope="module")
def client(shared_index: str) -> Iterator[TestClient]:
    """Read-only: used by tests that do not change the index."""
    with app_client(shared_index) as c:
        yield c


@pytest.fixture
def writable(index_copy: Path) -> Iterator[TestClient]:
    with app_client(index_copy) as c:
        yield c


def _query(built_index: BuiltIndex, name: str = "astronaut.jpg") -> DemoQuery:
    return next(q for q in built_index.collection.queries if q.image_id == name)


def _files(data: bytes, name: str = "photo.jpg") -> dict[str, tuple[str, bytes, str]]:
    return {"file": (name, data, "application/octet-stream")}


def _error(response: httpx.Response, status: int, code: str | None = None) -> dict[str, str]:
    assert response.status_code == status, response.text
    body = response.json()
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message"}
    assert "Traceback" not in response.text
    if code:
        assert body["error"]["code"] == code
    return body["error"]


def _outline(h: np.ndarray, width: int, height: int) -> np.ndarray:
    corners = (
        np.array([[0, 0, 1], [width, 0, 1], [width, height, 1], [0, height, 1]], float)
        @ np.asarray(h).T
    )
    return corners[:, :2] / corners[:, 2:]


# -- search ------------------------------------------------------------------------------
def test_search_finds_the_warped_image_with_its_transform_and_outline(
    client: TestClient, built_index: BuiltIndex
) -> None:
    for query in built_index.collection.queries:
        response = client.post("/v1/search", files=_files(query.path.read_bytes()))
        assert response.status_code == 200, response.text
        body = response.json()
        assert set(body) == {"results", "timing_ms", "query", "partial", "missing_shards"}
        assert body["partial"] is False and body["missing_shards"] == []  # one index
        first = body["results"][0]
        assert first["image_id"] == query.image_id
        assert first["num_inliers"] >= 12 and first["score"] >= first["num_inliers"]
        # transform maps database pixels into the query: compare the outline with the truth.
        truth = _outline(query.query_from_db, first["width"], first["height"])
        assert (
            np.abs(_outline(first["transform"], first["width"], first["height"]) - truth).max()
            < 6.0
        )
        assert np.abs(np.array(first["polygon"]) - truth).max() < 6.0
        warped = Image.open(query.path)
        assert body["query"]["width"] == warped.width and body["query"]["height"] == warped.height
        assert body["query"]["num_features"] > 0
        assert {"decode_extract", "rank", "verify", "total"} <= set(body["timing_ms"])
        scores = [r["score"] for r in body["results"]]
        assert scores == sorted(scores, reverse=True)


def test_search_options(client: TestClient, built_index: BuiltIndex) -> None:
    data = _query(built_index).path.read_bytes()
    plain = client.post(
        "/v1/search", params={"verify": "none", "top_k": 3}, files=_files(data)
    ).json()
    assert len(plain["results"]) == 3
    assert all(
        r["transform"] is None and r["polygon"] is None and r["num_inliers"] == 0
        for r in plain["results"]
    )
    hough = client.post("/v1/search", params={"verify": "hough"}, files=_files(data)).json()
    assert (
        hough["results"][0]["image_id"] == "astronaut.jpg"
        and hough["results"][0]["num_inliers"] >= 12
    )
    strict = client.post(
        "/v1/search", params={"min_inliers": 100000, "chamfer": "off"}, files=_files(data)
    ).json()
    assert all(r["polygon"] is None for r in strict["results"])
    full = client.post("/v1/search", files=_files(data)).json()
    w, h = full["query"]["width"], full["query"]["height"]
    region = client.post(
        "/v1/search", params={"roi": f"0,0,{w // 2},{h}"}, files=_files(data)
    ).json()
    assert 0 < region["query"]["num_features"] < full["query"]["num_features"]
    assert region["results"][0]["image_id"] == "astronaut.jpg"
    empty_region = client.post("/v1/search", params={"roi": "-10,-10,-5,-5"}, files=_files(data))
    assert empty_region.status_code == 200 and empty_region.json()["results"] == []
    words = client.post("/v1/search", params={"matching": "words"}, files=_files(data)).json()
    assert words["results"][0]["image_id"] == "astronaut.jpg"
    assert full["results"][0]["num_inliers"] > words["results"][0]["num_inliers"] >= 12


@pytest.mark.parametrize(
    "params",
    [
        {"top_k": 0},
        {"top_k": "ten"},
        {"top_k": 101},
        {"verify": "magic"},
        {"roi": "1,2,3"},
        {"roi": "5,5,1,1"},
        {"roi": "a,b,c,d"},
        {"min_inliers": 2},
        {"matching": "magic"},
        {"chamfer": "magic"},
        {"chamfer": ""},
        {"chamfer": "RESCUE"},
    ],
)
def test_search_rejects_bad_parameters(
    client: TestClient, built_index: BuiltIndex, params: dict[str, Any]
) -> None:
    response = client.post(
        "/v1/search", params=params, files=_files(_query(built_index).path.read_bytes())
    )
    _error(response, 422, "invalid_request")


def test_search_without_file_is_422(client: TestClient) -> None:
    _error(client.post("/v1/search"), 422, "invalid_request")
    _error(client.post("/v1/search", data={"x": "1"}), 422, "invalid_request")


def test_awkward_uploads_get_json_answers(
    client: TestClient, writable: TestClient, built_index: BuiltIndex
) -> None:
    photo = built_index.collection.images_dir / "coffee.jpg"
    uploads = corpus(photo)
    for name, data in uploads.items():
        for c, path in ((client, "/v1/search"), (writable, "/v1/images")):
            response = c.post(path, files=_files(data))
            assert response.status_code < 500, (name, path, response.text)
            assert response.headers["content-type"].startswith("application/json"), name
            if response.status_code >= 400:
                _error(response, response.status_code)
    expected = {
        "empty": 422,
        "text": 422,
        "one_pixel": 422,
        "truncated_jpeg": 422,
        "bomb_20000px_png": 413,
    }
    for name, status in expected.items():
        _error(client.post("/v1/search", files=_files(uploads[name])), status)
    assert client.post("/v1/search", files=_files(uploads["flat_grey"])).json()["results"] == []
    _error(writable.post("/v1/images", files=_files(uploads["flat_grey"])), 422, "no_features")
    rotated = client.post("/v1/search", files=_files(uploads["exif_rotated"])).json()
    original = Image.open(photo)
    assert (rotated["query"]["width"], rotated["query"]["height"]) == original.size  # shown upright
    assert rotated["results"][0]["image_id"] == "coffee.jpg"
    for name in ("png_16bit", "cmyk_jpeg", "gif", "webp"):
        assert (
            client.post("/v1/search", files=_files(uploads[name])).json()["results"][0]["image_id"]
            == "coffee.jpg"
        ), name


def test_upload_byte_limit_is_413(index_copy: Path, built_index: BuiltIndex) -> None:
    data = _query(built_index).path.read_bytes()
    with app_client(index_copy, max_upload_bytes=len(data) - 1) as c:
        _error(c.post("/v1/search", files=_files(data)), 413, "upload_too_large")
        _error(c.post("/v1/images", files=_files(data)), 413, "upload_too_large")
        # A body far over the limit is refused from its Content-Length, before it is read.
        huge = c.post(
            "/v1/search",
            content=b"x" * (len(data) + 200_000),
            headers={"content-type": "multipart/form-data; boundary=b"},
        )
        _error(huge, 413, "upload_too_large")
        # Without Content-Length (chunked), the bytes are counted as they arrive.
        boundary = b'--b\r\nContent-Disposition: form-data; name="file"; filename="q.jpg"\r\n\r\n'
        chunked = c.post(
            "/v1/search",
            content=iter([boundary] + [b"x" * 65536] * (len(data) // 65536 + 4)),
            headers={"content-type": "multipart/form-data; boundary=b"},
        )
        _error(chunked, 413, "upload_too_large")
    with app_client(index_copy, max_pixels=1000) as c:
        _error(c.post("/v1/search", files=_files(data)), 413, "image_too_large")


# -- images ------------------------------------------------------------------------------
def test_add_get_list_thumbnail_delete(writable: TestClient, built_index: BuiltIndex) -> None:
    query = _query(built_index, "rocket.jpg")
    data = query.path.read_bytes()
    added = writable.post(
        "/v1/images",
        files=_files(data),
        data={"image_id": "mine/rocket-photo", "metadata": json.dumps({"place": "launch pad"})},
    )
    assert added.status_code == 201, added.text
    assert added.json()["image_id"] == "mine/rocket-photo" and added.json()["num_features"] > 100
    assert added.json()["replaced"] is False
    record = writable.get("/v1/images/mine/rocket-photo").json()
    assert record["metadata"] == {"place": "launch pad"}
    assert (record["width"], record["height"]) == Image.open(query.path).size
    assert record["added_at"].endswith(("Z", "+00:00"))
    # Searchable at once: the query itself now matches best.
    hits = writable.post("/v1/search", files=_files(data)).json()["results"]
    assert hits[0]["image_id"] == "mine/rocket-photo" and hits[0]["metadata"] == {
        "place": "launch pad"
    }
    assert hits[1]["image_id"] == "rocket.jpg"
    thumb = writable.get("/v1/images/mine/rocket-photo/thumbnail")
    assert thumb.status_code == 200 and thumb.headers["content-type"] == "image/jpeg"
    assert max(Image.open(io.BytesIO(thumb.content)).size) <= 256
    cached = writable.get(
        "/v1/images/mine/rocket-photo/thumbnail", headers={"If-None-Match": thumb.headers["etag"]}
    )
    assert cached.status_code == 304
    # Replace by id.
    replaced = writable.post(
        "/v1/images",
        files=_files(_query(built_index, "coins.jpg").path.read_bytes()),
        data={"image_id": "mine/rocket-photo"},
    )
    assert replaced.status_code == 200 and replaced.json()["replaced"] is True
    assert writable.get("/v1/images/mine/rocket-photo").json()["metadata"] == {}
    hits = writable.post("/v1/search", files=_files(data)).json()["results"]
    assert hits[0]["image_id"] == "rocket.jpg"
    assert writable.get("/v1/stats").json()["images"] == len(built_index.collection.queries) + 1
    # Delete: never found again.
    assert writable.delete("/v1/images/mine/rocket-photo").status_code == 204
    _error(writable.get("/v1/images/mine/rocket-photo"), 404, "not_found")
    _error(writable.get("/v1/images/mine/rocket-photo/thumbnail"), 404, "not_found")
    _error(writable.delete("/v1/images/mine/rocket-photo"), 404, "not_found")
    coins = _query(built_index, "coins.jpg").path.read_bytes()
    assert all(
        h["image_id"] != "mine/rocket-photo"
        for h in writable.post("/v1/search", params={"top_k": 100}, files=_files(coins)).json()[
            "results"
        ]
    )


def test_add_without_id_makes_one(writable: TestClient, built_index: BuiltIndex) -> None:
    response = writable.post("/v1/images", files=_files(_query(built_index).path.read_bytes()))
    assert response.status_code == 201
    image_id = response.json()["image_id"]
    assert len(image_id) == 32 and int(image_id, 16) >= 0
    assert writable.get(f"/v1/images/{image_id}").status_code == 200


@pytest.mark.parametrize(
    "form",
    [
        {"metadata": "{not json"},
        {"metadata": "[1, 2]"},
        {"metadata": "3"},
        {"image_id": "x" * 1100},
        {"image_id": " padded "},
        {"image_id": "a\nb"},
        {"image_id": "/leading"},
    ],
)
def test_add_rejects_bad_fields(
    writable: TestClient, built_index: BuiltIndex, form: dict[str, str]
) -> None:
    response = writable.post(
        "/v1/images", files=_files(_query(built_index).path.read_bytes()), data=form
    )
    _error(response, 422, "invalid_request")


def test_add_without_file_is_422(writable: TestClient) -> None:
    _error(writable.post("/v1/images", data={"image_id": "x"}), 422, "invalid_request")


def test_writes_survive_a_restart(index_copy: Path, built_index: BuiltIndex) -> None:
    data = _query(built_index, "moon.jpg").path.read_bytes()
    with app_client(index_copy) as c:
        assert (
            c.post("/v1/images", files=_files(data), data={"image_id": "kept"}).status_code == 201
        )
        assert c.delete("/v1/images/page.jpg").status_code == 204
    with app_client(index_copy) as c:
        assert c.get("/v1/images/kept").status_code == 200
        assert c.post("/v1/search", files=_files(data)).json()["results"][0]["image_id"] == "kept"
        _error(c.get("/v1/images/page.jpg"), 404)
        page = _query(built_index, "page.jpg").path.read_bytes()
        assert all(
            h["image_id"] != "page.jpg"
            for h in c.post("/v1/search", files=_files(page)).json()["results"]
        )


def test_list_pages(client: TestClient, built_index: BuiltIndex) -> None:
    total = len(built_index.collection.queries)
    first = client.get("/v1/images", params={"limit": 5}).json()
    assert first["total"] == total and len(first["images"]) == 5 and first["offset"] == 0
    rest = client.get("/v1/images", params={"offset": 5, "limit": 100}).json()
    ids = [i["image_id"] for i in first["images"] + rest["images"]]
    assert sorted(ids) == sorted(q.image_id for q in built_index.collection.queries)
    assert (
        rest["images"][0]["thumbnail_url"]
        == f"/v1/images/{rest['images'][0]['image_id']}/thumbnail"
    )
    assert client.get("/v1/images", params={"offset": 1000}).json()["images"] == []
    assert (
        client.get("/v1/images", params={"limit": 10_000}).json()["limit"]
        == Settings().max_page_size
    )
    _error(client.get("/v1/images", params={"limit": 0}), 422, "invalid_request")
    _error(client.get("/v1/images", params={"offset": -1}), 422, "invalid_request")


def test_unknown_image_is_404(client: TestClient) -> None:
    _error(client.get("/v1/images/nope.jpg"), 404, "not_found")
    _error(client.get("/v1/images/nope.jpg/thumbnail"), 404, "not_found")
    _error(client.get("/v1/nothing-here"), 404)


#: Paths naming ids no image has: bytes that are not UTF-8 and an encoded surrogate (both
#: read as U+FFFD).
IMPOSSIBLE_IDS = ["%FF", "%ED%A0%80"]
#: Paths naming ids outside the id grammar: NUL (PostgreSQL's text refuses it), an id longer
#: than the catalogue holds.
INVALID_IDS = ["%00", "a%00b", "dir/%00/x", "x" * 1100]


@pytest.mark.parametrize("path", IMPOSSIBLE_IDS)
def test_an_id_no_image_can_have_is_404_on_every_backend(
    client: TestClient, writable: TestClient, path: str
) -> None:
    _error(client.get(f"/v1/images/{path}"), 404, "not_found")
    _error(client.get(f"/v1/images/{path}/thumbnail"), 404, "not_found")
    _error(writable.delete(f"/v1/images/{path}"), 404, "not_found")


@pytest.mark.parametrize("path", INVALID_IDS)
def test_an_id_outside_the_grammar_is_422_on_every_backend(
    client: TestClient, writable: TestClient, path: str
) -> None:
    _error(client.get(f"/v1/images/{path}"), 422, "invalid_request")
    _error(client.get(f"/v1/images/{path}/thumbnail"), 422, "invalid_request")
    _error(writable.delete(f"/v1/images/{path}"), 422, "invalid_request")


@pytest.mark.parametrize("offset", [2**31, 2**63 - 1])
def test_a_page_past_every_image_is_empty(client: TestClient, offset: int) -> None:
    page = client.get("/v1/images", params={"offset": offset, "limit": 5})
    assert page.status_code == 200, page.text
    assert page.json()["images"] == [] and page.json()["offset"] == offset


@pytest.mark.parametrize("offset", [2**63, 10**30])
def test_an_offset_past_the_largest_sql_integer_is_422(client: TestClient, offset: int) -> None:
    _error(client.get("/v1/images", params={"offset": offset, "limit": 5}), 422, "invalid_request")


@pytest.mark.parametrize(
    "metadata", ['{"score": NaN}', '{"x": [Infinity]}', '{"y": -Infinity}', '{"z": 1e400}']
)
def test_metadata_json_has_no_nan_or_infinity(
    writable: TestClient, built_index: BuiltIndex, metadata: str
) -> None:
    response = writable.post(
        "/v1/images",
        files=_files(_query(built_index).path.read_bytes()),
        data={"image_id": "nan", "metadata": metadata},
    )
    assert _error(response, 422, "invalid_request")["message"].startswith("metadata")
    _error(writable.get("/v1/images/nan"), 404)


def test_metadata_keeps_any_unicode_and_large_numbers_on_every_backend(
    writable: TestClient, built_index: BuiltIndex
) -> None:
    metadata = {
        "nul": "a\u0000b",
        "emoji": "📷",
        "big": 2**70,
        "small": 5e-324,
        "nested": [{"k": None}],
    }
    added = writable.post(
        "/v1/images",
        files=_files(_query(built_index).path.read_bytes()),
        data={"image_id": "odd/é 📷", "metadata": json.dumps(metadata)},
    )
    assert added.status_code == 201, added.text
    record = writable.get("/v1/images/odd/é 📷")
    assert record.status_code == 200 and record.json()["metadata"] == metadata


# -- other endpoints ---------------------------------------------------------------------
def test_stats_health_docs_and_page(client: TestClient, built_index: BuiltIndex) -> None:
    stats = client.get("/v1/stats").json()
    assert stats["images"] == len(built_index.collection.queries)
    assert stats["features"] > 1000 and stats["vocabulary_size"] > 100 and stats["index_bytes"] > 0
    assert client.get("/healthz").json() == {"status": "ok"}
    schema = client.get("/openapi.json").json()
    assert {"/v1/images", "/v1/search", "/v1/stats", "/healthz"} <= set(schema["paths"])
    assert client.get("/docs").status_code == 200
    page = client.get("/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert 'id="query-canvas"' in page.text and "<script>" in page.text


def test_wrong_method_is_json(client: TestClient) -> None:
    _error(client.put("/v1/search"), 405)


# -- access control ----------------------------------------------------------------------
def test_writes_need_a_key(index_copy: Path, built_index: BuiltIndex) -> None:
    data = _query(built_index).path.read_bytes()
    with app_client(index_copy, api_keys=f"other, {KEY}") as c:
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": f"Basic {KEY}"}):
            error = c.post("/v1/images", files=_files(data), headers=headers)
            _error(error, 401, "unauthorized")
            assert error.headers["www-authenticate"] == "Bearer"
            _error(c.delete("/v1/images/astronaut.jpg", headers=headers), 401, "unauthorized")
        assert c.post("/v1/search", files=_files(data)).status_code == 200  # public by default
        assert c.get("/v1/images").status_code == 200
        auth = {"Authorization": f"Bearer {KEY}"}
        assert c.post("/v1/images", files=_files(data), headers=auth).status_code == 201
        assert (
            c.delete(
                "/v1/images/astronaut.jpg", headers={"Authorization": "Bearer other"}
            ).status_code
            == 204
        )
    with app_client(index_copy, api_keys=KEY, public_search=False) as c:
        for path in (
            "/v1/images",
            "/v1/stats",
            "/v1/images/coins.jpg",
            "/v1/images/coins.jpg/thumbnail",
        ):
            _error(c.get(path), 401, "unauthorized")
            assert c.get(path, headers={"Authorization": f"Bearer {KEY}"}).status_code == 200
        _error(c.post("/v1/search", files=_files(data)), 401)
        assert (
            c.post(
                "/v1/search", files=_files(data), headers={"Authorization": f"Bearer {KEY}"}
            ).status_code
            == 200
        )
        assert c.get("/healthz").status_code == 200 and c.get("/").status_code == 200


# -- failures and design ----------------------------------------------------------------
def test_unexpected_errors_are_generic_500s(
    index_copy: Path,
    built_index: BuiltIndex,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:
    from viewfinder.service.search.visual_index import VisualIndex

    def broken(*args: Any, **kwargs: Any) -> None:
        raise RuntimeError("secret internal detail")

    monkeypatch.setattr(VisualIndex, "search", broken)
    with app_client(index_copy, raise_server_exceptions=False) as c:
        response = c.post("/v1/search", files=_files(_query(built_index).path.read_bytes()))
    error = _error(response, 500, "internal_error")
    assert "secret" not in response.text and error["message"] == "internal server error"
    logged = [r for r in caplog.records if r.name == "viewfinder.service" and r.exc_info]
    assert logged and "secret internal detail" in str(logged[0].exc_info[1])


def test_cpu_bound_endpoints_run_in_the_threadpool() -> None:
    for endpoint in (
        api.add_image,
        api.search,
        api.delete_image,
        api.list_images,
        api.get_thumbnail,
    ):
        assert not inspect.iscoroutinefunction(endpoint)


def test_a_missing_index_starts_not_ready_and_creates_nothing(tmp_path: Path) -> None:
    with app_client(tmp_path / "absent.sqlite") as c:  # see test_readiness.py
        assert c.get("/healthz").status_code == 200 and c.get("/readyz").status_code == 503
    assert not (tmp_path / "absent.sqlite").exists()
