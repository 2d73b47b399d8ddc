"""Search by an indexed image, raw-body uploads, `verified`/`verified_only`, the metadata
filter, `PATCH /v1/images/{id}` and 200 on a replacing add: against a real server on each
backend, and the errors of each through the application."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from demo_index import BuiltIndex
from fastapi.testclient import TestClient
from live_server import running_server

from viewfinder.service.api.app import create_app
from viewfinder.service.api.settings import Settings


def _photo(built_index: BuiltIndex, name: str) -> bytes:
    return (built_index.collection.images_dir / name).read_bytes()


def _warped(built_index: BuiltIndex, name: str) -> bytes:
    return next(q for q in built_index.collection.queries if q.image_id == name).path.read_bytes()


def _ids(response: httpx.Response) -> list[str]:
    assert response.status_code == 200, response.text
    return [h["image_id"] for h in response.json()["results"]]


def _error(response: httpx.Response, status: int, code: str | None = None) -> dict[str, str]:
    assert response.status_code == status, response.text
    body = response.json()
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message"}
    if code is not None:
        assert body["error"]["code"] == code, body
    return body["error"]


def _server_index(index_copy: str) -> Path | str:
    return Path(index_copy) if "://" not in index_copy else index_copy


def test_the_conveniences_on_a_live_server(index_copy: str, built_index: BuiltIndex) -> None:
    with running_server(_server_index(index_copy)) as server, server.client() as client:
        # A raw JPEG body adds an image (id and metadata as query parameters): 201, then 200 on
        # replace.
        copy = _warped(built_index, "coins.jpg")
        added = client.post(
            "/v1/images",
            content=copy,
            headers={"Content-Type": "image/jpeg"},
            params={"image_id": "copies/coins", "metadata": json.dumps({"kind": "copy", "n": 3})},
        )
        assert added.status_code == 201 and added.json()["replaced"] is False, added.text
        again = client.post(
            "/v1/images",
            content=copy,
            headers={"Content-Type": "application/octet-stream"},
            params={"image_id": "copies/coins", "metadata": json.dumps({"kind": "copy", "n": 3})},
        )
        assert again.status_code == 200 and again.json()["replaced"] is True, again.text
        multipart = client.post(
            "/v1/images",
            files={"file": ("c.jpg", copy)},
            data={"image_id": "copies/coins", "metadata": json.dumps({"kind": "copy", "n": 3})},
        )
        assert multipart.status_code == 200 and multipart.json()["replaced"] is True
        record = client.get("/v1/images/copies/coins").json()
        assert record["metadata"] == {"kind": "copy", "n": 3}

        # A raw body searches as the same photo in a form does.
        photo = _photo(built_index, "coins.jpg")
        raw = client.post("/v1/search", content=photo, headers={"Content-Type": "image/jpeg"})
        form = client.post("/v1/search", files={"file": ("q.jpg", photo)})
        assert _ids(raw) == _ids(form) and _ids(raw)[:2] in (
            ["coins.jpg", "copies/coins"],
            ["copies/coins", "coins.jpg"],
        )
        hits = raw.json()["results"]
        assert all(h["verified"] == (h["transform"] is not None) for h in hits)
        assert any(h["verified"] for h in hits) and any(not h["verified"] for h in hits)

        # verified_only drops the unverified padding.
        verified = client.post(
            "/v1/search",
            content=photo,
            headers={"Content-Type": "image/jpeg"},
            params={"verified_only": "true"},
        )
        assert _ids(verified) == [h["image_id"] for h in hits if h["verified"]]
        assert all(h["verified"] for h in verified.json()["results"])

        # Query expansion keeps every verified hit and reports its stage; a bad value is a 422.
        expanded = client.post(
            "/v1/search",
            content=photo,
            headers={"Content-Type": "image/jpeg"},
            params={"expand": "true"},
        )
        assert {h["image_id"] for h in hits if h["verified"]} <= {
            h["image_id"] for h in expanded.json()["results"] if h["verified"]
        }
        assert "expand" in expanded.json()["timing_ms"] and "expand" not in raw.json()["timing_ms"]
        _error(
            client.post(
                "/v1/search",
                content=photo,
                headers={"Content-Type": "image/jpeg"},
                params={"expand": "maybe"},
            ),
            422,
        )

        # Search by an indexed image: no upload; the image itself is left out unless asked for.
        by_id = client.post("/v1/search", params={"image_id": "coins.jpg", "top_k": 5})
        assert _ids(by_id)[0] == "copies/coins" and "coins.jpg" not in _ids(by_id)
        assert (
            by_id.json()["results"][0]["verified"]
            and by_id.json()["results"][0]["num_inliers"] >= 20
        )
        assert (
            by_id.json()["query"]["num_features"]
            == client.get("/v1/images/coins.jpg").json()["num_features"]
        )
        with_self = client.post(
            "/v1/search", params={"image_id": "coins.jpg", "exclude_self": "false"}
        )
        assert _ids(with_self)[0] == "coins.jpg" and "copies/coins" in _ids(with_self)[:2]

        # The filter: only images whose metadata matches are shortlisted.
        copies = client.post(
            "/v1/search",
            content=photo,
            headers={"Content-Type": "image/jpeg"},
            params=[("filter", "kind:copy"), ("filter", "n:3")],
        )
        assert _ids(copies) == ["copies/coins"] and copies.json()["results"][0]["verified"]
        assert (
            _ids(
                client.post(
                    "/v1/search", params=[("image_id", "copies/coins"), ("filter", "kind:copy")]
                )
            )
            == []
        )

        # PATCH replaces the metadata, and the filter sees it at once.
        patched = client.patch(
            "/v1/images/coins.jpg", json={"metadata": {"kind": "original", "year": 2024}}
        )
        assert patched.status_code == 200 and patched.json()["metadata"] == {
            "kind": "original",
            "year": 2024,
        }
        assert patched.json()["image_id"] == "coins.jpg"
        assert client.get("/v1/images/coins.jpg").json()["metadata"] == {
            "kind": "original",
            "year": 2024,
        }
        assert _ids(
            client.post(
                "/v1/search", params=[("image_id", "copies/coins"), ("filter", "year:2024")]
            )
        ) == ["coins.jpg"]
        _error(client.patch("/v1/images/no/such/image", json={"metadata": {}}), 404, "not_found")
        _error(client.post("/v1/search", params={"image_id": "no/such/image"}), 404, "not_found")


@pytest.fixture
def writable(index_copy: str) -> Iterator[TestClient]:
    with TestClient(create_app(Settings(index=index_copy, max_upload_bytes=200_000))) as client:
        yield client


def test_the_errors_of_the_conveniences(writable: TestClient, built_index: BuiltIndex) -> None:
    small = _photo(built_index, "camera.jpg")
    assert len(small) < 200_000
    search = "/v1/search"
    # Bad filter syntax.
    for bad in ("kind", ":copy", ""):
        message = _error(
            writable.post(search, params={"filter": bad, "image_id": "coins.jpg"}),
            422,
            "invalid_request",
        )["message"]
        assert message.startswith("filter:")
    # Unknown or impossible ids.
    _error(writable.post(search, params={"image_id": "nope"}), 404, "not_found")
    _error(writable.post(search, params={"image_id": "a//b"}), 422, "invalid_request")
    _error(writable.patch("/v1/images/nope", json={"metadata": {"a": 1}}), 404, "not_found")
    # An image and an id at once, or a roi with an id.
    _error(
        writable.post(
            search,
            params={"image_id": "coins.jpg"},
            content=small,
            headers={"Content-Type": "image/jpeg"},
        ),
        422,
        "invalid_request",
    )
    _error(
        writable.post(search, params={"image_id": "coins.jpg", "roi": "0,0,10,10"}),
        422,
        "invalid_request",
    )
    # Raw bodies past the limit: declared, and streamed without a length.
    big = b"\xff" * 300_000
    for path in (search, "/v1/images"):
        _error(
            writable.post(path, content=big, headers={"Content-Type": "image/jpeg"}),
            413,
            "upload_too_large",
        )
        chunked = writable.post(
            path, content=iter([b"\xff" * 50_000] * 5), headers={"Content-Type": "image/png"}
        )
        _error(chunked, 413, "upload_too_large")
        # Neither a form nor an image.
        _error(
            writable.post(path, content=b"{}", headers={"Content-Type": "application/json"}),
            415,
            "unsupported_media_type",
        )
        _error(writable.post(path, content=b"hello", headers={"Content-Type": "text/plain"}), 415)
        # An empty or undecodable raw body.
        _error(
            writable.post(path, content=b"", headers={"Content-Type": "image/jpeg"}),
            422,
            "invalid_image",
        )
        _error(
            writable.post(path, content=b"not an image", headers={"Content-Type": "image/jpeg"}),
            422,
            "invalid_image",
        )
    # Query parameters with a form, and bad raw-add parameters.
    _error(
        writable.post("/v1/images", files={"file": ("s.jpg", small)}, params={"image_id": "x"}), 422
    )
    _error(
        writable.post(
            "/v1/images",
            content=small,
            headers={"Content-Type": "image/jpeg"},
            params={"image_id": ""},
        ),
        422,
        "invalid_request",
    )
    _error(
        writable.post(
            "/v1/images",
            content=small,
            headers={"Content-Type": "image/jpeg"},
            params={"metadata": "[1]"},
        ),
        422,
        "invalid_request",
    )
    # PATCH checks the metadata as an add does, and its body.
    for body in ({"metadata": [1]}, {"metadata": "x"}, {}, {"metadata": {"k": "x" * 100_000}}):
        _error(writable.patch("/v1/images/coins.jpg", json=body), 422, "invalid_request")
    nan = writable.patch(
        "/v1/images/coins.jpg",
        content=b'{"metadata": {"v": NaN}}',
        headers={"Content-Type": "application/json"},
    )
    _error(nan, 422, "invalid_request")
    _error(writable.patch("/v1/images/coins.jpg/thumbnail", json={"metadata": {}}), 405)
    assert writable.get("/v1/images/coins.jpg").json()["metadata"] == {}  # nothing was written
    # A raw add without parameters makes an id; verified_only with verify=none finds nothing.
    made = writable.post("/v1/images", content=small, headers={"Content-Type": "image/jpeg"})
    assert made.status_code == 201 and len(made.json()["image_id"]) == 32
    none = writable.post(
        search,
        content=small,
        headers={"Content-Type": "image/jpeg"},
        params={"verify": "none", "verified_only": "true"},
    )
    assert none.status_code == 200 and none.json()["results"] == []


def test_assignment_sets_how_many_leaves_a_query_descriptor_votes_in(
    writable: TestClient, built_index: BuiltIndex
) -> None:
    photo = _photo(built_index, "coins.jpg")

    def search(**params: Any) -> httpx.Response:
        return writable.post(
            "/v1/search",
            content=photo,
            headers={"Content-Type": "image/jpeg"},
            params={"verify": "none", "top_k": 5, **params},
        )

    def scores(response: httpx.Response) -> dict[str, float]:
        assert response.status_code == 200, response.text
        return {h["image_id"]: h["bow_score"] for h in response.json()["results"]}

    default, three = scores(search()), scores(search(assignment=3))
    one = scores(search(assignment=1))
    assert default == three  # the default assigns each descriptor to 3 leaves
    assert next(iter(one)) == next(iter(default)) == "coins.jpg"
    assert one != default  # the extra leaves' votes count
    # With plain tf-idf each descriptor ranks with its own word, whatever the assignment.
    assert scores(search(ranking="tfidf", assignment=3)) == scores(
        search(ranking="tfidf", assignment=1)
    )
    for bad in (0, 17, "two"):
        _error(search(assignment=bad), 422, "invalid_request")


def test_the_openapi_document_describes_the_conveniences(writable: TestClient) -> None:
    document: dict[str, Any] = writable.get("/openapi.json").json()
    search = document["paths"]["/v1/search"]["post"]
    params = {p["name"]: p for p in search["parameters"]}
    assert {"image_id", "exclude_self", "verified_only", "filter", "assignment"} <= set(params)
    assert set(search["requestBody"]["content"]) == {
        "multipart/form-data",
        "image/*",
        "application/octet-stream",
    }
    assert search["requestBody"]["required"] is False and "415" in search["responses"]
    add = document["paths"]["/v1/images"]["post"]
    assert {"200", "201", "415"} <= set(add["responses"]) and add["requestBody"]["required"] is True
    form = add["requestBody"]["content"]["multipart/form-data"]["schema"]["properties"]
    assert {"file", "image_id", "metadata"} == set(form) and "pattern" in form["image_id"]
    assert {"image_id", "metadata"} <= {p["name"] for p in add["parameters"]}
    patch = document["paths"]["/v1/images/{image_id}"]["patch"]
    assert "requestBody" in patch and "200" in patch["responses"]
    assert "verified" in document["components"]["schemas"]["SearchHit"]["required"]
