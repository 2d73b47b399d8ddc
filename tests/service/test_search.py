"""The query pipeline end to end on synthetic scenes with known transforms, plus the
re-ranking rule."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest
from synthetic_scenes import SCENE_SIZE, copy_index, encode_png, textured_scene, write_scenes
from threadpoolctl import threadpool_limits

import service.search as search_module
from indexer.build import BuildOptions, build_folder
from indexer.decode import DecodeOptions, ImageDecodeError
from indexer.features import FeatureOptions, extract_features
from indexer.vocabulary import VocabularyOptions
from service.search import VERIFY_MODES, Hit, SearchOptions, Searcher, order_candidates
from service.verification import project_outline
from storage.index_store import IndexStore, IndexStoreError

W, H = SCENE_SIZE
SEEDS = range(100, 106)
#: A mild perspective: database pixels → query pixels.
PERSPECTIVE = np.array([[0.92, 0.07, 14.0], [-0.05, 0.96, 10.0], [1.5e-4, -1.0e-4, 1.0]])


def _warp(image: np.ndarray, query_from_db: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    return cv2.warpPerspective(image, query_from_db, size, flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=128)


def _name(seed: int) -> str:
    return f"scene{seed}.png"


@pytest.fixture(scope="module")
def index(tmp_path_factory) -> IndexStore:
    folder = tmp_path_factory.mktemp("db")
    write_scenes(folder, SEEDS)  # scene{seed}.png, as `_name` says
    store = IndexStore(tmp_path_factory.mktemp("index") / "index.sqlite")
    options = BuildOptions(workers=1, vocabulary=VocabularyOptions(branching=10, depth=3, seed=0))
    threads = cv2.getNumThreads()  # an in-process build leaves OpenCV on one thread
    with threadpool_limits(limits=1):  # tiny k-means nodes: threads only cost start-up
        summary = build_folder(store, folder, options, progress=False)
    cv2.setNumThreads(threads)
    assert summary.indexed == len(SEEDS) and not summary.failed
    yield store
    store.close()


@pytest.fixture(scope="module")
def searcher(index) -> Searcher:
    return Searcher(index)


@pytest.fixture(scope="module")
def warped_query() -> bytes:
    return encode_png(_warp(textured_scene(102), PERSPECTIVE, (W, H)))


def _corner_error(query_from_db: np.ndarray, truth: np.ndarray, width: float = W, height: float = H) -> float:
    return float(np.abs(project_outline(query_from_db, width, height) - project_outline(truth, width, height)).max())


# -- re-ranking rule ---------------------------------------------------------------------
def test_order_candidates_puts_verified_images_first_by_inliers():
    bow = np.array([0.9, 0.8, 0.7, 0.6, 0.5])
    inliers = np.array([3, 40, 12, 40, 11])
    order, score = order_candidates(bow, inliers, min_inliers=12)
    assert order.tolist() == [1, 3, 2, 0, 4]
    np.testing.assert_allclose(score, [0.9, 40.8, 12.7, 40.6, 0.5])
    assert order.dtype == np.int64


def test_order_candidates_keeps_bow_order_without_verification():
    bow = np.array([0.9, 0.5, 0.5, 0.1])
    order, score = order_candidates(bow, np.zeros(4, np.int64), min_inliers=12)
    assert order.tolist() == [0, 1, 2, 3]  # equal scores keep their bag-of-words position
    np.testing.assert_array_equal(score, bow)


def test_order_candidates_of_nothing():
    order, score = order_candidates(np.zeros(0), np.zeros(0, np.int64), 12)
    assert order.size == 0 and score.size == 0


# -- end to end ----------------------------------------------------------------------------
@pytest.mark.parametrize("verify", VERIFY_MODES)
def test_a_warped_copy_finds_its_original(searcher, warped_query, verify):
    result = searcher.search(warped_query, SearchOptions(verify=verify))
    assert result.hits and isinstance(result.hits[0], Hit)
    top = result.hits[0]
    assert top.image_id == _name(102)
    assert (top.width, top.height) == (W, H)
    assert result.num_query_features > 50
    assert all(a.score >= b.score for a, b in zip(result.hits, result.hits[1:]))
    if verify == "none":
        assert all(h.num_inliers == 0 and h.query_from_db is None and h.polygon is None for h in result.hits)
        assert all(h.score == h.bow_score for h in result.hits)
    else:
        assert top.num_inliers >= SearchOptions().min_inliers
        assert top.score == pytest.approx(top.num_inliers + top.bow_score)
        assert top.query_from_db.shape == (3, 3)
        # query_from_db maps database pixels into the query: the known warp.
        assert _corner_error(top.query_from_db, PERSPECTIVE) < 3.0
        np.testing.assert_allclose(top.polygon, project_outline(top.query_from_db, W, H))
        for other in result.hits[1:]:
            assert other.num_inliers < top.num_inliers


@pytest.mark.parametrize("verify", ["ransac", "hough"])
def test_transform_is_in_original_query_pixels_when_the_query_is_shrunk(index, verify):
    """A bigger, rotated query, shrunk for extraction: the transform still refers to the
    query's own pixels."""
    angle, scale = np.radians(12.0), 1.5
    similarity = np.array([[scale * np.cos(angle), -scale * np.sin(angle), 60.0],
                           [scale * np.sin(angle), scale * np.cos(angle), 10.0], [0.0, 0.0, 1.0]])
    query = _warp(textured_scene(104), similarity, (560, 420))
    small = Searcher(index, FeatureOptions(decode=DecodeOptions(max_side=400)))
    result = small.search(encode_png(query), SearchOptions(verify=verify))
    top = result.hits[0]
    assert top.image_id == _name(104) and top.query_from_db is not None
    assert _corner_error(top.query_from_db, similarity) < 4.0


def test_jpeg_query(searcher):
    query = _warp(textured_scene(101), PERSPECTIVE, (W, H))
    data = cv2.imencode(".jpg", query, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
    top = searcher.search(data, SearchOptions(verify="ransac")).hits[0]
    assert top.image_id == _name(101) and _corner_error(top.query_from_db, PERSPECTIVE) < 3.0


def test_top_k_and_timing(searcher, warped_query):
    result = searcher.search(warped_query, SearchOptions(top_k=2, verify="ransac"))
    assert len(result.hits) <= 2
    assert {"decode_extract", "quantize", "rank", "verify", "total"} <= set(result.timing_ms)
    assert all(v >= 0 for v in result.timing_ms.values())
    assert result.timing_ms["total"] >= result.timing_ms["decode_extract"]


def test_unreachable_min_inliers_means_no_transform(searcher, warped_query):
    result = searcher.search(warped_query, SearchOptions(verify="ransac", min_inliers=10_000))
    assert result.hits[0].image_id == _name(102)  # bag-of-words order still finds it
    assert all(h.query_from_db is None and h.num_inliers == 0 for h in result.hits)


def test_search_features_equals_search(searcher, warped_query):
    by_bytes = searcher.search(warped_query, SearchOptions(verify="hough"))
    by_features = searcher.search_features(extract_features(warped_query), SearchOptions(verify="hough"))
    assert [h.image_id for h in by_bytes.hits] == [h.image_id for h in by_features.hits]
    assert [h.num_inliers for h in by_bytes.hits] == [h.num_inliers for h in by_features.hits]


# -- region of interest ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def two_scene_query() -> bytes:
    """Scene 102 warped on the left half of a 640 × 240 canvas, scene 105 shifted into the
    right half."""
    left = _warp(textured_scene(102), PERSPECTIVE, (W, H))
    right = textured_scene(105)
    return encode_png(np.hstack([left, right]))


def test_roi_search_uses_only_the_features_inside_it(searcher, two_scene_query, monkeypatch):
    seen = []
    original = search_module.verify_matches

    def spy(method, query_keypoints, *args, **kwargs):
        seen.append(np.array(query_keypoints))
        return original(method, query_keypoints, *args, **kwargs)

    monkeypatch.setattr(search_module, "verify_matches", spy)
    roi = (330.0, 5.0, 640.0, 235.0)
    features = extract_features(two_scene_query)
    result = searcher.search(two_scene_query, SearchOptions(verify="ransac"), roi=roi)
    assert result.num_query_features == features.within(roi).num_features < features.num_features
    assert seen
    for keypoints in seen:
        x, y = keypoints[:, 0], keypoints[:, 1]
        assert np.all((x >= 330) & (x < 640) & (y >= 5) & (y < 235))
    top = result.hits[0]
    assert top.image_id == _name(105)
    shift = np.array([[1.0, 0, 320.0], [0, 1.0, 0], [0, 0, 1.0]])  # ROI keeps query coordinates
    assert _corner_error(top.query_from_db, shift) < 3.0


@pytest.mark.parametrize("roi, expected", [((0, 0, 320, 240), 102), ((320, 0, 640, 240), 105)])
def test_roi_selects_which_object_is_searched(searcher, two_scene_query, roi, expected):
    for verify in VERIFY_MODES:
        assert searcher.search(two_scene_query, SearchOptions(verify=verify), roi=roi).hits[0].image_id == _name(expected)


def test_an_empty_roi_finds_nothing(searcher, two_scene_query):
    result = searcher.search(two_scene_query, roi=(5, 5, 6, 6))
    assert result.num_query_features == 0 and result.hits == []


# -- index changes and errors ------------------------------------------------------------------
def test_a_deleted_image_is_never_returned(index, warped_query, tmp_path):
    store = copy_index(index, tmp_path / "copy.sqlite")
    searcher = Searcher(store)
    assert searcher.search(warped_query).hits[0].image_id == _name(102)
    store.delete_image(_name(102))
    for verify in VERIFY_MODES:
        result = searcher.search(warped_query, SearchOptions(verify=verify, top_k=len(SEEDS)))
        assert _name(102) not in [h.image_id for h in result.hits]
        assert all(h.query_from_db is None for h in result.hits)
    store.compact()
    assert _name(102) not in [h.image_id for h in searcher.search(warped_query).hits]
    store.close()


def test_unknown_verification_is_refused(searcher, warped_query):
    with pytest.raises(ValueError):
        searcher.search(warped_query, SearchOptions(verify="magic"))
    with pytest.raises(ValueError):
        searcher.search(warped_query, SearchOptions(matching="magic"))


# -- descriptor codes ------------------------------------------------------------------------
def test_the_index_keeps_a_code_per_feature(index, searcher):
    assert searcher.tree.code is not None
    records = index.list_images(0, 100)
    codes = index.descriptor_codes([r.pk for r in records])
    geometry = index.keypoints([r.pk for r in records])
    for r in records:
        assert codes[r.pk].shape == (r.num_features, searcher.tree.code.dims)
        assert codes[r.pk].shape[0] == geometry[r.pk][0].shape[0]


@pytest.mark.parametrize("verify", ["ransac", "hough"])
def test_descriptor_matching_finds_more_inliers_than_shared_words(searcher, warped_query, verify):
    by_codes = searcher.search(warped_query, SearchOptions(verify=verify, matching="descriptors")).hits[0]
    by_words = searcher.search(warped_query, SearchOptions(verify=verify, matching="words")).hits[0]
    assert by_codes.image_id == by_words.image_id == _name(102)
    assert by_codes.num_inliers > by_words.num_inliers
    assert _corner_error(by_codes.query_from_db, PERSPECTIVE) < 3.0


def test_an_index_without_codes_falls_back_to_words(tmp_path, warped_query):
    folder = tmp_path / "db"
    write_scenes(folder, SEEDS[:4])
    store = IndexStore(tmp_path / "plain.sqlite")
    options = BuildOptions(workers=1, descriptor_code=None,
                           vocabulary=VocabularyOptions(branching=10, depth=3, seed=0))
    with threadpool_limits(limits=1):
        build_folder(store, folder, options, progress=False)
    searcher = Searcher(store)
    assert searcher.tree.code is None
    assert store.descriptor_codes([r.pk for r in store.list_images(0, 10)]) == {}
    default = searcher.search(warped_query, SearchOptions())
    words = searcher.search(warped_query, SearchOptions(matching="words"))
    assert default.hits[0].image_id == _name(102)
    assert [(h.image_id, h.num_inliers) for h in default.hits] == [(h.image_id, h.num_inliers) for h in words.hits]
    store.close()


def test_bad_query_bytes_raise_image_decode_error(searcher):
    with pytest.raises(ImageDecodeError):
        searcher.search(b"definitely not an image")


def test_an_index_without_vocabulary_cannot_be_searched(tmp_path):
    with pytest.raises(IndexStoreError):
        Searcher(IndexStore(tmp_path / "empty.sqlite"))


def test_a_featureless_query_finds_nothing(searcher):
    result = searcher.search(encode_png(np.full((H, W), 128, np.uint8)), SearchOptions(verify="ransac"))
    assert result.hits == [] and result.num_query_features == 0


def test_shortlist_smaller_than_top_k(searcher, warped_query):
    result = searcher.search(warped_query, replace(SearchOptions(verify="ransac"), top_k=5, shortlist=1))
    assert result.hits[0].image_id == _name(102) and result.hits[0].query_from_db is not None
    assert all(h.query_from_db is None for h in result.hits[1:])  # only the shortlist is verified
