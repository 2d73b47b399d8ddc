"""Edge verification over HTTP: a low-texture photo (scikit-image's `cell`, a smooth blob
with a handful of features) added to the demo index through the API and searched with a
warped view of it on a real server, on each backend; `chamfer=off` leaves it unverified,
the default rescues it by its edges with an outline near the true one; and `verified_by`
in every hit."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from demo_index import BuiltIndex
from live_server import running_server

from viewfinder.service.evaluation.demo_collection import (
    DemoCollectionOptions,
    make_demo_collection,
)
from viewfinder.service.search.verification import project_outline


def _area(outline: np.ndarray) -> float:
    x, y = outline[:, 0], outline[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def test_a_low_texture_view_is_rescued_by_its_edges(
    index_copy: str, built_index: BuiltIndex, tmp_path: Path
) -> None:
    low = make_demo_collection(tmp_path / "low", DemoCollectionOptions(photos=("cell",)))
    (query,) = low.queries
    location = Path(index_copy) if "://" not in index_copy else index_copy
    with running_server(location) as server, server.client() as client:
        photo = (low.images_dir / query.image_id).read_bytes()
        added = client.post(
            "/v1/images", files={"file": ("cell.jpg", photo)}, data={"image_id": "cell.jpg"}
        )
        assert added.status_code == 201, added.text
        view = query.path.read_bytes()

        def search(**params: str) -> dict:
            response = client.post("/v1/search", params=params, files={"file": ("q.jpg", view)})
            assert response.status_code == 200, response.text
            return response.json()

        keypoints_only = search(chamfer="off")
        top = keypoints_only["results"][0]
        assert top["image_id"] == "cell.jpg"  # the ranking finds it, keypoints cannot verify it
        assert not any(h["verified"] for h in keypoints_only["results"])
        assert all(h["verified_by"] is None for h in keypoints_only["results"])
        assert "chamfer" not in keypoints_only["timing_ms"]

        rescued = search()  # the default: rescue
        top = rescued["results"][0]
        assert top["image_id"] == "cell.jpg" and top["verified"] and top["verified_by"] == "edges"
        assert 0 < top["num_inliers"] < 12 and top["score"] > 12  # ranked as min_inliers
        # A disc shows no rotation: the outline is where the view is, of its size.
        truth = project_outline(query.query_from_db, top["width"], top["height"])
        outline = np.array(top["polygon"])
        diagonal = np.hypot(top["width"], top["height"])
        assert np.linalg.norm(outline.mean(axis=0) - truth.mean(axis=0)) < 0.05 * diagonal
        assert 0.75 < _area(outline) / _area(truth) < 1.33
        assert not any(h["verified"] for h in rescued["results"][1:])
        assert rescued["timing_ms"]["chamfer"] > 0

        # A photo its keypoints verify: no rescue runs, and its hit says so.
        coins = next(q for q in built_index.collection.queries if q.image_id == "coins.jpg")
        textured = client.post("/v1/search", files={"file": ("q.jpg", coins.path.read_bytes())})
        assert textured.status_code == 200
        results = textured.json()["results"]
        assert results[0]["image_id"] == "coins.jpg" and results[0]["verified_by"] == "keypoints"
        assert all(h["verified_by"] in ("keypoints", None) for h in results)
        assert "chamfer" not in textured.json()["timing_ms"]
