"""`return_matches` on `POST /v1/search`: each verified hit's inlier matches in the response,
for an upload and for an indexed image, null otherwise, and the OpenAPI document's account
of them; through the application on each backend."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from demo_index import BuiltIndex
from fastapi.testclient import TestClient

from viewfinder.service.api.app import create_app
from viewfinder.service.api.settings import Settings
from viewfinder.service.search.verification import MAX_INLIER_PAIRS, reprojection_errors


@pytest.fixture(scope="module")
def client(shared_index: str) -> Iterator[TestClient]:
    with TestClient(create_app(Settings(index=shared_index))) as c:
        yield c


def _search(client: TestClient, **params: Any) -> dict[str, Any]:
    data = params.pop("data", None)
    files = {"file": ("q.jpg", data, "image/jpeg")} if data is not None else None
    response = client.post("/v1/search", params=params, files=files)
    assert response.status_code == 200, response.text
    return response.json()


def _check_matches(body: dict[str, Any]) -> int:
    """Every verified hit's matches agree with its transform and lie inside both images;
    the others have none. The number of verified hits."""
    query = body["query"]
    verified = 0
    for hit in body["results"]:
        if not hit["verified"]:
            assert hit["matches"] is None
            continue
        verified += 1
        matches = np.array(hit["matches"], np.float64)
        assert matches.shape == (min(hit["num_inliers"], MAX_INLIER_PAIRS), 4)
        assert np.all(matches[:, :2] <= [query["width"], query["height"]])
        assert np.all(matches[:, 2:] <= [hit["width"], hit["height"]])
        assert np.all(matches >= -0.5)
        errors = reprojection_errors(np.array(hit["transform"]), matches[:, :2], matches[:, 2:])
        assert errors.max() < 6.0  # the verifiers' inlier tolerance, px
    return verified


def test_return_matches_gives_each_verified_hit_its_inliers(
    client: TestClient, built_index: BuiltIndex
) -> None:
    for query in built_index.collection.queries[:5]:
        data = query.path.read_bytes()
        for verify in ("ransac", "hough"):
            body = _search(client, data=data, verify=verify, return_matches="true")
            assert body["results"][0]["image_id"] == query.image_id
            assert _check_matches(body) >= 1
            first = np.array(body["results"][0]["matches"])
            truth = reprojection_errors(query.query_from_db, first[:, :2], first[:, 2:])
            assert np.median(truth) < 1.0  # the known warp: each pair is one scene point
        plain = _search(client, data=data)
        assert all(h["matches"] is None for h in plain["results"])
        assert [h["image_id"] for h in plain["results"]] == [
            h["image_id"] for h in _search(client, data=data, return_matches="false")["results"]
        ]


def test_return_matches_with_an_indexed_image_and_expansion(client: TestClient) -> None:
    body = _search(
        client, image_id="coins.jpg", exclude_self="false", expand="true", return_matches="true"
    )
    top = body["results"][0]
    assert top["image_id"] == "coins.jpg" and _check_matches(body) >= 1
    matches = np.array(top["matches"])
    # The image against itself: most pairs join a keypoint to itself.
    assert np.median(np.hypot(*(matches[:, :2] - matches[:, 2:]).T)) < 1.0
    unverified = _search(client, image_id="coins.jpg", verify="none", return_matches="true")
    assert all(h["matches"] is None for h in unverified["results"])


def test_a_bad_return_matches_is_422(client: TestClient, built_index: BuiltIndex) -> None:
    response = client.post("/v1/search", params={"image_id": "coins.jpg", "return_matches": "x"})
    assert response.status_code == 422 and response.json()["error"]["code"] == "invalid_request"


def test_the_openapi_document_describes_the_matches(client: TestClient) -> None:
    document = client.get("/openapi.json").json()
    params = {p["name"]: p for p in document["paths"]["/v1/search"]["post"]["parameters"]}
    assert params["return_matches"]["schema"]["type"] == "boolean"
    assert params["return_matches"]["schema"]["default"] is False
    assert "query_x" in params["return_matches"]["description"]
    hit = document["components"]["schemas"]["SearchHit"]
    assert "matches" not in hit["required"]
    matches = hit["properties"]["matches"]
    array = next(s for s in matches["anyOf"] if s.get("type") == "array")
    assert array["maxItems"] == MAX_INLIER_PAIRS
    assert array["items"] == {
        "type": "array",
        "items": {"type": "number"},
        "minItems": 4,
        "maxItems": 4,
    }
    assert "query_x, query_y, db_x, db_y" in matches["description"]
