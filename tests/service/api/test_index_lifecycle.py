"""What the HTTP service inherits from the index object: the index's own extraction
settings, and exact tf-idf cosines (divided by the images' hub factors) after online adds
and deletes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from demo_index import TEST_VOCABULARY, BuiltIndex
from fastapi.testclient import TestClient

from viewfinder.indexer.build import BuildOptions, build_folder
from viewfinder.indexer.decode import DecodeOptions
from viewfinder.indexer.features import FeatureOptions
from viewfinder.indexer.indexing import IndexingOptions
from viewfinder.service.api.app import create_app
from viewfinder.service.api.settings import Settings
from viewfinder.service.search.visual_index import VisualIndex

#: An index that records settings other than the defaults (3000 keypoints, 1024 px).
SMALL_FEATURES = FeatureOptions(max_keypoints=300, decode=DecodeOptions(max_side=400))


def _files(data: bytes) -> dict[str, tuple[str, bytes, str]]:
    return {"file": ("photo.jpg", data, "application/octet-stream")}


def test_http_search_extracts_with_the_settings_the_index_records(
    built_index: BuiltIndex, tmp_path: Path
) -> None:
    path = tmp_path / "small.sqlite"
    options = BuildOptions(
        workers=1,
        vocabulary=TEST_VOCABULARY,
        indexing=IndexingOptions(features=SMALL_FEATURES, thumbnails=False),
    )
    with VisualIndex.create(path) as index:
        build_folder(index, built_index.collection.images_dir, options, progress=False)
    query = built_index.collection.queries[0]
    data = query.path.read_bytes()
    with VisualIndex.open(path) as index:
        direct = index.search(data)
    assert direct.num_query_features <= SMALL_FEATURES.max_keypoints
    with TestClient(create_app(Settings(index=str(path)))) as client:
        response = client.post("/v1/search", files=_files(data))
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["query"]["num_features"] == direct.num_query_features
    assert [r["image_id"] for r in body["results"]] == [h.image_id for h in direct.hits]
    assert body["results"][0]["image_id"] == query.image_id
    np.testing.assert_allclose(body["results"][0]["polygon"], direct.hits[0].polygon, atol=1e-3)


def _dense_scores(index: VisualIndex, query_words: np.ndarray) -> dict[str, float]:
    """Cosines of the query against every live image, from dense vectors weighted with the
    idf stored in the index and `tf ** tf_power`, computed here from the stored words."""
    stored = index.store.stored_weighting()
    assert stored is not None
    idf = stored.idf.astype(np.float64)
    power = index.weighting.tf_power
    num_words = idf.size

    def vector(words: np.ndarray) -> np.ndarray:
        return np.bincount(words, minlength=num_words).astype(np.float64) ** power * idf

    q = vector(query_words)
    ids = {r.pk: r.image_id for r in index.store.list_images(limit=10_000)}
    # Each image's hub factor, from the last prepare (1 for images added after it).
    factors = stored.hub_factors if stored.hub_factors is not None else np.ones(0)
    out = {}
    for pk, words in index.store.iter_image_words():
        d = vector(words)
        denominator = np.linalg.norm(q) * np.linalg.norm(d)
        factor = float(factors[pk]) if pk < factors.size else 1.0
        out[ids[pk]] = float(q @ d / denominator) / factor if denominator > 0 else 0.0
    return out


def test_scores_stay_exact_cosines_after_20_adds_and_10_deletes_over_http(
    built_index: BuiltIndex, index_copy: Path
) -> None:
    collection = built_index.collection
    uploads = [q.path for q in collection.queries] + sorted(collection.images_dir.iterdir())
    uploads = (uploads * 2)[:20]
    with TestClient(create_app(Settings(index=str(index_copy)))) as client:
        for i, path in enumerate(uploads):
            response = client.post(
                "/v1/images", files=_files(path.read_bytes()), data={"image_id": f"added/{i:02d}"}
            )
            assert response.status_code == 201, response.text
        for i in range(0, 20, 2):
            assert client.delete(f"/v1/images/added/{i:02d}").status_code == 204
        stats = client.get("/v1/stats").json()
        assert (stats["added_since_prepare"], stats["deleted_since_prepare"]) == (20, 10)
        probes = [q.path.read_bytes() for q in collection.queries[:4]]
        answers = [
            client.post("/v1/search?verify=none&top_k=100&ranking=tfidf", files=_files(data)).json()
            for data in probes
        ]
    with VisualIndex.open(index_copy) as index:
        for data, answer in zip(probes, answers, strict=True):
            words = index.require_tree().quantize(index.extract(data).descriptors)
            expected = _dense_scores(index, words)
            got = {r["image_id"]: r["bow_score"] for r in answer["results"]}
            assert got, "the probe found nothing"
            assert set(got) == {k for k, v in expected.items() if v > 0} or len(got) == 100
            for image_id, score in got.items():
                assert score == pytest.approx(expected[image_id], abs=1e-6), image_id
            assert not any(
                image_id in got for image_id in (f"added/{i:02d}" for i in range(0, 20, 2))
            )
