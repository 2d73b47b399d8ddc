"""`viewfinder.open` and its `Index` on the demo index: opened by path, URL and layout file;
searched with a path, bytes and arrays alike; filters, options and regions; adding,
deleting, preparing and listing; the records `pandas.DataFrame` takes; the errors."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from demo_index import TEST_PHOTOS, TEST_VOCABULARY, BuiltIndex, copy_index
from PIL import Image

import viewfinder
from viewfinder.indexer.build import BuildOptions, build_folder
from viewfinder.results import RECORD_KEYS
from viewfinder.service.api.schemas import SearchHit
from viewfinder.service.search.geometry import project_outline
from viewfinder.service.search.metadata_filter import parse_filter
from viewfinder.service.search.sharded_index import ShardedIndex
from viewfinder.service.search.visual_index import VisualIndex
from viewfinder.storage.shard_layout import init_layout


def _query(built: BuiltIndex, image_id: str) -> Path:
    return next(q.path for q in built.collection.queries if q.image_id == image_id)


def _summary(result: viewfinder.SearchResult) -> list[tuple[str, float, int, bool]]:
    return [(h.image_id, h.score, h.num_inliers, h.verified) for h in result]


@pytest.fixture(scope="module")
def sharded_layout(built_index: BuiltIndex, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The layout file of a 2-shard index of the demo images, with the demo's vocabulary."""
    layout = init_layout(tmp_path_factory.mktemp("sharded") / "shards.toml", 2, "shards")
    with VisualIndex.open(built_index.path) as one, ShardedIndex.create(layout.path) as sharded:
        sharded.set_vocabulary(one.require_tree(), one.settings)
        options = BuildOptions(workers=1, vocabulary=TEST_VOCABULARY)
        summary = build_folder(sharded, built_index.collection.images_dir, options, False)
    assert summary.indexed == len(TEST_PHOTOS) and not summary.failed
    return layout.path


@pytest.fixture
def index_with_copy(built_index: BuiltIndex, tmp_path: Path) -> Path:
    """A copy of the demo index with the warped coins.jpg added as `copy-of-coins`."""
    path = copy_index(built_index.path, tmp_path / "index")
    with viewfinder.open(path) as index:
        index.add(_query(built_index, "coins.jpg"), "copy-of-coins", {"kind": "copy", "n": 3})
    return path


def test_one_index_opens_by_path_and_by_url_and_finds_the_photo(
    shared_index: str, built_index: BuiltIndex
) -> None:
    with viewfinder.open(shared_index) as index:
        assert isinstance(index.engine, VisualIndex)
        result = index.search(_query(built_index, "chelsea.jpg"), top_k=3)
        assert len(index) == len(TEST_PHOTOS) and "chelsea.jpg" in index
    assert [h.image_id for h in result][0] == "chelsea.jpg" and result[0].verified
    assert len(result) == 3 and result.num_query_features > 0 and result.timing_ms["total"] > 0
    if "://" not in shared_index:  # the same file named by an SQLAlchemy URL
        with viewfinder.open(f"sqlite:///{shared_index}") as by_url:
            again = by_url.search(_query(built_index, "chelsea.jpg"), top_k=3)
        assert _summary(again) == _summary(result)


def test_a_sharded_index_opens_by_its_layout_file_and_answers_as_one_index(
    sharded_layout: Path, built_index: BuiltIndex
) -> None:
    photo = _query(built_index, "coffee.jpg")
    with viewfinder.open(sharded_layout) as sharded, viewfinder.open(built_index.path) as one:
        assert isinstance(sharded.engine, ShardedIndex)
        result, expected = sharded.search(photo, top_k=5), one.search(photo, top_k=5)
        assert sorted(i.image_id for i in sharded.images()) == sorted(
            i.image_id for i in one.images()
        )
        assert sharded.stats()["images"] == len(TEST_PHOTOS) and len(sharded.stats()["shards"]) == 2
    assert [h.image_id for h in result] == [h.image_id for h in expected]
    np.testing.assert_allclose([h.score for h in result], [h.score for h in expected], atol=1e-6)
    assert result[0].image_id == "coffee.jpg" and result[0].verified and not result.partial


def test_a_path_its_bytes_and_its_pixels_give_the_same_hits(built_index: BuiltIndex) -> None:
    path = _query(built_index, "chelsea.jpg")
    rgb = np.asarray(Image.open(path).convert("RGB"))
    grey = np.asarray(Image.open(path).convert("L"))
    with viewfinder.open(built_index.path) as index:
        by_path = index.search(path, top_k=5)
        results = [
            index.search(str(path), top_k=5),
            index.search(path.read_bytes(), top_k=5),
            index.search(bytearray(path.read_bytes()), top_k=5),
            index.search(cv2.imread(str(path)), top_k=5),  # BGR, as OpenCV reads it
            index.search(np.ascontiguousarray(rgb[..., ::-1]), top_k=5),
            index.search(grey, top_k=5),
        ]
    for result in results:
        assert _summary(result) == _summary(by_path)
        assert result.num_query_features == by_path.num_query_features
        np.testing.assert_array_equal(result[0].transform, by_path[0].transform)


def test_a_hit_maps_the_image_into_the_photo_as_the_warp_did(built_index: BuiltIndex) -> None:
    query = next(q for q in built_index.collection.queries if q.image_id == "astronaut.jpg")
    with viewfinder.open(built_index.path) as index:
        best = index.search(query.path, top_k=1)[0]
    assert best.image_id == "astronaut.jpg" and best.verified and best.num_inliers >= 20
    assert best.transform is not None and best.transform.shape == (3, 3)
    assert best.polygon is not None and best.polygon.shape == (4, 2)
    truth = project_outline(query.query_from_db, best.width, best.height)
    assert np.abs(best.polygon - truth).max() < 5.0  # px
    np.testing.assert_allclose(
        best.polygon, project_outline(best.transform, best.width, best.height)
    )


def test_records_have_the_http_names_and_plain_values(built_index: BuiltIndex) -> None:
    with viewfinder.open(built_index.path) as index:
        result = index.search(_query(built_index, "rocket.jpg"), top_k=4)
    records = result.to_records()
    assert RECORD_KEYS == tuple(k for k in SearchHit.model_fields if k != "thumbnail_url")
    assert len(records) == 4 and all(tuple(r) == RECORD_KEYS for r in records)
    plain = {"image_id": str, "score": float, "bow_score": float, "num_inliers": int}
    plain |= {"verified": bool, "metadata": dict, "width": int, "height": int}
    for record in records:
        assert all(type(record[key]) is kind for key, kind in plain.items()), record
        for key, shape in (("transform", (3, 3)), ("polygon", (4, 2))):
            value = record[key]
            assert value is None or (type(value) is np.ndarray and value.shape == shape)
            assert (value is None) == (not record["verified"])
    assert records[0]["image_id"] == "rocket.jpg" and records[0]["verified"]
    columns = {key: [r[key] for r in records] for key in RECORD_KEYS}  # a DataFrame's columns
    assert columns["score"] == sorted(columns["score"], reverse=True)


def test_hits_and_results_print_readably(built_index: BuiltIndex) -> None:
    with viewfinder.open(built_index.path) as index:
        result = index.search(_query(built_index, "moon.jpg"), top_k=2)
        empty = index.search(_query(built_index, "moon.jpg"), filter={"no-such-key": "x"})
        assert repr(index) == f"<viewfinder.Index {str(built_index.path)!r} (VisualIndex)>"
    lines = repr(result).splitlines()
    assert lines[0].startswith("SearchResult: 2 hits (1 verified), ")
    assert lines[1].split() == ["rank", "image_id", "score", "inliers", "verified"]
    assert lines[2].split()[:2] == ["1", "moon.jpg"] and lines[2].endswith("✓")
    assert lines[3].split()[:2] == ["2", result[1].image_id] and not lines[3].endswith("✓")
    assert repr(result[0]).startswith("Hit(image_id='moon.jpg', score=")
    assert (
        "verified=True, verified_by='keypoints', transform=<3×3 array>, polygon=<4×2 array>"
        in repr(result[0])
    )
    assert "transform=None, polygon=None" in repr(result[1])
    assert repr(empty).startswith("SearchResult: 0 hits (0 verified)") and len(empty) == 0


def test_search_image_finds_the_copy_and_itself_unless_excluded(index_with_copy: Path) -> None:
    with viewfinder.open(index_with_copy) as index:
        excluded = index.search_image("coins.jpg", top_k=3)
        kept = index.search_image("coins.jpg", top_k=3, exclude_self=False)
        with pytest.raises(KeyError, match="no-such-image"):
            index.search_image("no-such-image")
    assert excluded[0].image_id == "copy-of-coins" and excluded[0].verified
    assert "coins.jpg" not in [h.image_id for h in excluded]
    assert kept[0].image_id == "coins.jpg" and "load" in kept.timing_ms


def test_a_filter_keeps_the_images_whose_metadata_has_each_value(
    index_with_copy: Path, built_index: BuiltIndex
) -> None:
    photo = _query(built_index, "coins.jpg")
    with viewfinder.open(index_with_copy) as index:
        unfiltered = index.search(photo, top_k=3)
        by_text = index.search(photo, top_k=3, filter={"kind": "copy"})
        by_number = index.search(photo, top_k=3, filter={"kind": "copy", "n": 3})
        parsed = index.search(photo, top_k=3, filter=parse_filter(["n:3"]))
        none = index.search(photo, top_k=3, filter={"n": 4})
        other = index.search_image("coins.jpg", top_k=3, filter={"kind": "copy"})
        with pytest.raises(viewfinder.FilterError, match="must be a string, number"):
            index.search(photo, filter={"kind": ["copy"]})
        with pytest.raises(TypeError, match="filter must be a mapping"):
            index.search(photo, filter="kind:copy")
    assert {h.image_id for h in unfiltered} >= {"coins.jpg", "copy-of-coins"}
    for result in (by_text, by_number, parsed, other):
        assert [h.image_id for h in result] == ["copy-of-coins"] and result[0].verified
        assert result[0].metadata == {"kind": "copy", "n": 3}
    assert len(none) == 0


def test_search_settings_by_name(built_index: BuiltIndex) -> None:
    photo = _query(built_index, "page.jpg")
    with viewfinder.open(built_index.path) as index:
        default = index.search(photo, top_k=5)
        hough = index.search(photo, top_k=5, verify="hough", verified_only=True)
        unverified = index.search(photo, top_k=5, verify="none")
        strict = index.search(photo, top_k=5, min_inliers=100_000, chamfer="off")
        by_edges = index.search(photo, top_k=5, min_inliers=100_000)  # rescue, the default
        tfidf = index.search(photo, top_k=5, ranking="tfidf", matching="words", shortlist=20)
        one_leaf = index.search(photo, top_k=5, verify="none", assignment=1)
        with pytest.raises(ValueError, match="multiple_assignment"):
            index.search(photo, assignment=0)
        with pytest.raises(TypeError, match="unknown search options \\['top'\\]"):
            index.search(photo, top=5)
        with pytest.raises(ValueError, match="magic"):
            index.search(photo, verify="magic")
        with pytest.raises(ValueError, match="magic"):
            index.search(photo, chamfer="magic")
    assert default[0].image_id == "page.jpg" and default[0].verified
    assert default[0].verified_by == "keypoints"
    assert [h.image_id for h in hough] == ["page.jpg"]
    assert not any(h.verified for h in unverified) and unverified[0].transform is None
    assert not any(h.verified for h in strict)
    assert by_edges[0].image_id == "page.jpg" and by_edges[0].verified_by == "edges"
    assert tfidf[0].image_id == "page.jpg" and tfidf[0].bow_score != default[0].bow_score
    assert one_leaf[0].image_id == "page.jpg" and one_leaf[0].bow_score != unverified[0].bow_score


def test_a_region_searches_with_the_features_inside_it(built_index: BuiltIndex) -> None:
    photo = _query(built_index, "retina.jpg")
    with viewfinder.open(built_index.path) as index:
        whole = index.search(photo, top_k=1)
        half = index.search(photo, top_k=1, roi=(0, 0, whole.query_width / 2, whole.query_height))
        as_text = index.search(photo, top_k=1, roi=f"0,0,{whole.query_width / 2},1e6")
        with pytest.raises(viewfinder.RoiError):
            index.search(photo, roi=(10, 10, 5, 5))
    assert 0 < half.num_query_features < whole.num_query_features
    assert as_text.num_query_features == half.num_query_features


def test_add_delete_prepare_stats_and_images_round_trip(
    index_copy: str, built_index: BuiltIndex
) -> None:
    photo = _query(built_index, "camera.jpg")
    with viewfinder.open(index_copy) as index:
        first = index.add(photo, metadata={"shelf": "A"})  # the file's name as its id
        again = index.add(photo.read_bytes(), "camera-bytes")
        pixels = index.add(cv2.imread(str(photo)), "camera-pixels", {"shelf": "B"})
        replaced = index.add(photo, "camera-bytes")
        assert (first.image_id, first.replaced, first.num_features > 0) == (
            "camera.jpg",
            True,  # the demo's camera.jpg, replaced by its warped copy
            True,
        )
        assert (again.replaced, pixels.replaced, replaced.replaced) == (False, False, True)
        stats = index.stats()
        assert stats["images"] == len(TEST_PHOTOS) + 2 and stats["added_since_prepare"] == 4
        listed = {info.image_id: info for info in index.images()}
        assert len(listed) == len(index) == len(TEST_PHOTOS) + 2
        assert listed["camera.jpg"].metadata == {"shelf": "A"}
        assert listed["camera.jpg"].source_path == str(photo)
        assert listed["camera-pixels"].source_path is None
        assert listed["camera-pixels"].added_at.tzinfo is not None
        assert index.get("camera-bytes") == listed["camera-bytes"] and index.get("nope") is None
        hits = index.search(photo, top_k=3, filter={"shelf": "B"})
        assert [h.image_id for h in hits] == ["camera-pixels"] and hits[0].verified
        updated = index.update_metadata("camera-bytes", {"shelf": "B"})
        assert updated.metadata == {"shelf": "B"} == index.get("camera-bytes").metadata
        with pytest.raises(KeyError, match="not-indexed"):
            index.update_metadata("not-indexed", {})
        thumbnail = index.thumbnail("camera-bytes")
        assert thumbnail is not None and thumbnail[:2] == b"\xff\xd8"  # a JPEG
        assert index.thumbnail("not-indexed") is None

        assert index.delete(["camera-bytes", "camera-pixels", "not-indexed"]) == 2
        assert index.delete("camera-bytes") == 0
        assert "camera-pixels" not in index and len(index) == len(TEST_PHOTOS)
        summary = index.prepare()
        assert summary.num_images == len(TEST_PHOTOS) and summary.num_weighted_words > 0
        after = index.stats()
        assert (after["added_since_prepare"], after["deleted_since_prepare"]) == (0, 0)
        assert after["prepared_generation"] is not None
        top = index.search(photo, top_k=3)
    assert top[0].image_id == "camera.jpg" and top[0].metadata == {"shelf": "A"}
    assert "camera-bytes" not in [h.image_id for h in top]


def test_what_cannot_be_an_image_is_refused(
    index_copy: str, built_index: BuiltIndex, tmp_path: Path
) -> None:
    photo = _query(built_index, "coins.jpg")
    with viewfinder.open(index_copy) as index:
        for bad in (
            b"not an image",
            b"",
            np.zeros((64, 64), np.float32),
            np.zeros((64, 64, 2), np.uint8),
            np.zeros((0, 0), np.uint8),
            np.zeros((4, 4), np.uint8),  # below min_side
        ):
            with pytest.raises(viewfinder.ImageDecodeError):
                index.search(bad)
        with pytest.raises(FileNotFoundError):
            index.search(tmp_path / "missing.jpg")
        with pytest.raises(TypeError, match="an image is a file path"):
            index.search(42)  # type: ignore[arg-type]
        with pytest.raises(viewfinder.NoFeaturesError):
            index.add(np.full((64, 64), 128, np.uint8), "flat")
        with pytest.raises(ValueError, match="image_id is needed"):
            index.add(np.zeros((64, 64), np.uint8))
        with pytest.raises(ValueError, match="cannot be stored: an image id holds no control"):
            index.add(photo, "\x00")
        with pytest.raises(viewfinder.MetadataError):
            index.add(photo, "nan", {"value": float("nan")})
        assert len(index) == len(TEST_PHOTOS)


def test_a_missing_or_unbuilt_index_is_refused_clearly(tmp_path: Path) -> None:
    with pytest.raises(viewfinder.IndexStoreError, match="no index at"):
        viewfinder.open(tmp_path / "missing.sqlite")
    with pytest.raises(viewfinder.IndexStoreError, match="no index at"):
        viewfinder.open(f"sqlite:///{tmp_path / 'missing.sqlite'}")
    with pytest.raises(viewfinder.ShardLayoutError, match="does not exist"):
        viewfinder.open(tmp_path / "shards.toml")
    VisualIndex.create(tmp_path / "empty.sqlite").close()
    with pytest.raises(viewfinder.IndexStoreError, match="no vocabulary yet"):
        viewfinder.open(tmp_path / "empty.sqlite")
    assert not (tmp_path / "missing.sqlite").exists()


def test_the_package_exports_its_names_and_loads_the_engine_only_when_used() -> None:
    for name in viewfinder.__all__:
        assert getattr(viewfinder, name) is not None
    assert sorted(viewfinder.__all__) == sorted(dir(viewfinder))
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        viewfinder.nothing  # noqa: B018
    probe = (
        "import sys, viewfinder.service.cli, viewfinder.storage.catalogue; "
        "print(sorted(m for m in sys.modules if m in ('viewfinder.index', "
        "'viewfinder.service.search.index_location')))"
    )
    result = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"
