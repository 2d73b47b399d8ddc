"""The query pipeline end to end through `VisualIndex` on synthetic scenes with known
transforms, plus the re-ranking rule, the query's resolution, concurrent writes and
read-only opening."""

from __future__ import annotations

import hashlib
import sqlite3
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import closing
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from postgres_server import copy_index_rows
from synthetic_scenes import SCENE_SIZE, copy_index, encode_png, textured_scene, write_scenes
from threadpoolctl import threadpool_limits

import viewfinder.service.search.candidates as candidates_module
from viewfinder.indexer.build import BuildOptions, build_folder
from viewfinder.indexer.decode import DecodeOptions, ImageDecodeError
from viewfinder.indexer.features import FeatureOptions, Features
from viewfinder.indexer.indexing import IndexingOptions, IndexSettings
from viewfinder.indexer.vocabulary import VocabularyOptions
from viewfinder.service.search.query import (
    Hit,
    MatchingMode,
    SearchOptions,
    SearchResult,
    VerifyMode,
    order_candidates,
)
from viewfinder.service.search.verification import VerificationOptions, project_outline
from viewfinder.service.search.visual_index import VisualIndex
from viewfinder.storage.index_store import IndexStoreError

W, H = SCENE_SIZE
SEEDS = range(100, 106)
VERIFY_MODES = [m.value for m in VerifyMode]
#: A mild perspective: database pixels → query pixels.
PERSPECTIVE = np.array([[0.92, 0.07, 14.0], [-0.05, 0.96, 10.0], [1.5e-4, -1.0e-4, 1.0]])
BUILD = BuildOptions(workers=1, vocabulary=VocabularyOptions(branching=10, depth=3, seed=0))


def _warp(image: np.ndarray, query_from_db: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    return cv2.warpPerspective(
        image,
        query_from_db,
        size,
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=128,
    )


def _upscale(factor: float) -> np.ndarray:
    """The map of `cv2.resize` by `factor` on pixel centres: (x + ½)·f − ½."""
    offset = 0.5 * (factor - 1.0)
    return np.array([[factor, 0.0, offset], [0.0, factor, offset], [0.0, 0.0, 1.0]])


def _name(seed: int) -> str:
    return f"scene{seed}.png"


def _build(index: VisualIndex, folder: Path, options: BuildOptions = BUILD) -> None:
    threads = cv2.getNumThreads()  # an in-process build leaves OpenCV on one thread
    with threadpool_limits(limits=1):  # tiny k-means nodes: threads only cost start-up
        summary = build_folder(index, folder, options, progress=False)
    cv2.setNumThreads(threads)
    assert summary.indexed > 0 and not summary.failed


@pytest.fixture(scope="module")
def scene_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("db")
    write_scenes(folder, SEEDS)  # scene{seed}.png, as `_name` says
    return folder


@pytest.fixture(scope="module")
def index(tmp_path_factory: pytest.TempPathFactory, scene_folder: Path) -> Iterator[VisualIndex]:
    """The shared index of the scenes; read-only (see `copy_index`)."""
    index = VisualIndex.create(tmp_path_factory.mktemp("index") / "index.sqlite")
    _build(index, scene_folder)
    assert index.store.count_images() == len(SEEDS)
    yield index
    index.close()


def _index_like(
    index: VisualIndex, path: Path, folder: Path, settings: IndexSettings
) -> VisualIndex:
    """A new index at `path` with `index`'s vocabulary and `settings`, over `folder`,
    reopened from disk (so what it records is what is used)."""
    with VisualIndex.create(path) as new:
        new.set_vocabulary(index.require_tree(), settings)
        _build(new, folder)
    return VisualIndex.open(path)


@pytest.fixture(scope="module")
def warped_query() -> bytes:
    return encode_png(_warp(textured_scene(102), PERSPECTIVE, (W, H)))


def _corner_error(
    query_from_db: np.ndarray, truth: np.ndarray, width: float = W, height: float = H
) -> float:
    return float(
        np.abs(
            project_outline(query_from_db, width, height) - project_outline(truth, width, height)
        ).max()
    )


def _assert_ordered(result: SearchResult, options: SearchOptions) -> None:
    """Finite scores, in the order and with the values `order_candidates` gives."""
    bow = np.array([h.bow_score for h in result.hits])
    inliers = np.array([h.num_inliers for h in result.hits], np.int64)
    scores = np.array([h.score for h in result.hits])
    assert np.all(np.isfinite(scores)) and np.all(np.isfinite(bow))
    order, expected = order_candidates(bow, inliers, options.min_inliers)
    assert order.tolist() == list(range(len(result.hits)))
    np.testing.assert_allclose(scores, expected)


# -- options ----------------------------------------------------------------------------------
def test_search_options_coerce_strings_and_refuse_bad_values() -> None:
    options = SearchOptions(verify="hough", matching="words")
    assert options.verify is VerifyMode.HOUGH and options.matching is MatchingMode.WORDS
    assert (
        SearchOptions().verify is VerifyMode.RANSAC
        and SearchOptions().matching is MatchingMode.DESCRIPTORS
    )
    for bad in ({"verify": "magic"}, {"matching": "magic"}, {"top_k": 0}, {"shortlist": 0}):
        with pytest.raises(ValueError):
            SearchOptions(**bad)


def test_min_inliers_belongs_to_the_verification_options() -> None:
    options = SearchOptions(verification=VerificationOptions(min_inliers=5))
    assert (
        options.min_inliers == 5
        and SearchOptions().min_inliers == VerificationOptions().min_inliers
    )
    with pytest.raises(TypeError):
        SearchOptions(min_inliers=5)  # type: ignore[call-arg]
    with pytest.raises(AttributeError):
        options.min_inliers = 7  # type: ignore[misc]


# -- re-ranking rule ---------------------------------------------------------------------
def test_order_candidates_puts_verified_images_first_by_inliers() -> None:
    bow = np.array([0.9, 0.8, 0.7, 0.6, 0.5])
    inliers = np.array([3, 40, 12, 40, 11])
    order, score = order_candidates(bow, inliers, min_inliers=12)
    assert order.tolist() == [1, 3, 2, 0, 4]
    np.testing.assert_allclose(score, [0.9, 40.8, 12.7, 40.6, 0.5])
    assert order.dtype == np.int64


def test_order_candidates_puts_weak_models_before_no_model() -> None:
    """Unverified images with a model too weak to accept come after the verified ones, by
    its inliers, before those with none; each keeps its bag-of-words score."""
    bow = np.array([0.9, 0.8, 0.7, 0.6, 0.5])
    inliers = np.array([0, 0, 20, 0, 0])
    weak = np.array([0, 7, 0, 9, 7])
    order, score = order_candidates(bow, inliers, 12, weak)
    assert order.tolist() == [2, 3, 1, 4, 0]
    np.testing.assert_allclose(score, [0.9, 0.8, 20.7, 0.6, 0.5])


def test_order_candidates_keeps_bow_order_without_verification() -> None:
    bow = np.array([0.9, 0.5, 0.5, 0.1])
    order, score = order_candidates(bow, np.zeros(4, np.int64), min_inliers=12)
    assert order.tolist() == [0, 1, 2, 3]  # equal scores keep their bag-of-words position
    np.testing.assert_array_equal(score, bow)


def test_order_candidates_of_nothing() -> None:
    order, score = order_candidates(np.zeros(0), np.zeros(0, np.int64), 12)
    assert order.size == 0 and score.size == 0


# -- end to end ----------------------------------------------------------------------------
@pytest.mark.parametrize("verify", VERIFY_MODES)
def test_a_warped_copy_finds_its_original(
    index: VisualIndex, warped_query: bytes, verify: str
) -> None:
    options = SearchOptions(verify=verify)
    result = index.search(warped_query, options)
    assert result.hits and isinstance(result.hits[0], Hit)
    top = result.hits[0]
    assert top.image_id == _name(102)
    assert (top.width, top.height) == (W, H)
    assert (result.query_width, result.query_height) == (W, H)
    assert result.num_query_features > 50
    _assert_ordered(result, options)
    if verify == "none":
        assert all(
            h.num_inliers == 0 and h.query_from_db is None and h.polygon is None
            for h in result.hits
        )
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


@pytest.fixture(scope="module")
def shrinking_index(
    index: VisualIndex, tmp_path_factory: pytest.TempPathFactory, scene_folder: Path
) -> Iterator[VisualIndex]:
    """The scenes indexed with `max_side=400`: larger queries are shrunk before extraction."""
    features = FeatureOptions(decode=DecodeOptions(max_side=400))
    settings = IndexSettings(IndexingOptions(features=features), index.weighting)
    small = _index_like(
        index, tmp_path_factory.mktemp("small") / "index.sqlite", scene_folder, settings
    )
    yield small
    small.close()


@pytest.mark.parametrize("verify", ["ransac", "hough"])
def test_transform_is_in_original_query_pixels_when_the_query_is_shrunk(
    shrinking_index: VisualIndex, verify: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A bigger, rotated query (1120 × 840 px), shrunk to 400 px for extraction by what the
    index records: the transform still refers to the query's own pixels."""
    assert shrinking_index.feature_options.decode.max_side == 400
    angle, scale = np.radians(12.0), 1.5
    similarity = np.array(
        [
            [scale * np.cos(angle), -scale * np.sin(angle), 60.0],
            [scale * np.sin(angle), scale * np.cos(angle), 10.0],
            [0.0, 0.0, 1.0],
        ]
    )
    query = cv2.resize(
        _warp(textured_scene(104), similarity, (560, 420)),
        (1120, 840),
        interpolation=cv2.INTER_CUBIC,
    )
    truth = _upscale(2.0) @ similarity
    data = encode_png(query)
    features = shrinking_index.extract(data)
    assert features.scale == pytest.approx(400 / 1120) and (features.width, features.height) == (
        1120,
        840,
    )
    scales: list[float] = []
    original = candidates_module.verify_matches

    def spy(mode, query, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003, ANN202
        scales.append(query.scale)
        return original(mode, query, *args, **kwargs)

    monkeypatch.setattr(candidates_module, "verify_matches", spy)
    result = shrinking_index.search(data, SearchOptions(verify=verify))
    assert scales and all(s == pytest.approx(400 / 1120) for s in scales)  # fitted in detection px
    assert (result.query_width, result.query_height) == (1120, 840)
    assert result.num_query_features == features.num_features > 50
    assert features.keypoints[:, 0].max() > 800  # keypoints are reported in query pixels
    top = result.hits[0]
    assert top.image_id == _name(104) and top.query_from_db is not None
    assert _corner_error(top.query_from_db, truth) < 8.0  # 4 px at the warp's own 560 px
    np.testing.assert_allclose(top.polygon, project_outline(top.query_from_db, W, H))


#: Photo-sized scenes, and the known warp scaled to them.
BIG_SIZE = (1008, 756)
BIG_SEEDS = range(300, 304)
BIG_PERSPECTIVE = np.diag([3.15, 3.15, 1.0]) @ PERSPECTIVE @ np.diag([1 / 3.15, 1 / 3.15, 1.0])


@pytest.fixture(scope="module")
def photo_index(
    index: VisualIndex, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[VisualIndex]:
    """`BIG_SEEDS` scenes of 1008 × 756 px indexed with the default settings (max_side=1024)."""
    folder = tmp_path_factory.mktemp("photos")
    for seed in BIG_SEEDS:
        (folder / _name(seed)).write_bytes(encode_png(textured_scene(seed, size=BIG_SIZE)))
    big = _index_like(
        index, tmp_path_factory.mktemp("photo-index") / "index.sqlite", folder, IndexSettings()
    )
    assert big.feature_options.decode.max_side == 1024
    yield big
    big.close()


def _ripple(image: np.ndarray, amplitude: float = 2.5, wavelength: float = 400.0) -> np.ndarray:
    """`image` bent by a smooth sinusoidal displacement of `amplitude` px: like a real photo
    (lens distortion, relief), no homography fits it exactly, so true matches scatter a few
    pixels around the best fit and the verifiers' pixel tolerances matter."""
    h, w = image.shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    map_x = x + amplitude * np.sin(2 * np.pi * y / wavelength)
    map_y = y + amplitude * np.sin(2 * np.pi * x / wavelength)
    return cv2.remap(
        image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=128
    )


@pytest.fixture(scope="module")
def photo_queries() -> tuple[bytes, bytes]:
    """Scene 301 warped and rippled at 1008 × 756 px, and the same photo upscaled 4× to
    4032 × 3024 px."""
    query = _ripple(_warp(textured_scene(301, size=BIG_SIZE), BIG_PERSPECTIVE, BIG_SIZE))
    return encode_png(query), encode_png(
        cv2.resize(query, (4 * BIG_SIZE[0], 4 * BIG_SIZE[1]), interpolation=cv2.INTER_CUBIC)
    )


@pytest.mark.parametrize("verify", ["ransac", "hough"])
def test_the_same_photo_at_4032_and_1008_px_gets_the_same_top_hit(
    photo_index: VisualIndex, photo_queries: tuple[bytes, bytes], verify: str
) -> None:
    """Verification tolerances are in detection pixels: a 4× larger upload of the same photo
    (shrunk to 1024 px for extraction) verifies like the 1008 px one. (With tolerances in
    original query pixels, the 4032 px query keeps about a fifth of the inliers.)"""
    small, large = photo_queries
    options = SearchOptions(verify=verify)
    at_1008 = photo_index.search(small, options)
    at_4032 = photo_index.search(large, options)
    assert (at_4032.query_width, at_4032.query_height) == (4032, 3024)
    top_small, top_large = at_1008.hits[0], at_4032.hits[0]
    assert top_small.image_id == top_large.image_id == _name(301)
    assert top_small.num_inliers >= 100  # found with many inliers
    assert abs(top_large.num_inliers - top_small.num_inliers) <= 0.1 * top_small.num_inliers
    assert _corner_error(top_small.query_from_db, BIG_PERSPECTIVE, *BIG_SIZE) < 4.0
    # Each transform is in its own query's pixels.
    assert _corner_error(top_large.query_from_db, _upscale(4.0) @ BIG_PERSPECTIVE, *BIG_SIZE) < 16.0


def test_jpeg_query(index: VisualIndex) -> None:
    query = _warp(textured_scene(101), PERSPECTIVE, (W, H))
    data = cv2.imencode(".jpg", query, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
    top = index.search(data, SearchOptions(verify="ransac")).hits[0]
    assert top.image_id == _name(101) and _corner_error(top.query_from_db, PERSPECTIVE) < 3.0


def test_top_k_and_timing(index: VisualIndex, warped_query: bytes) -> None:
    result = index.search(warped_query, SearchOptions(top_k=2, verify="ransac"))
    assert len(result.hits) == 2
    assert {"decode_extract", "quantize", "rank", "verify", "total"} <= set(result.timing_ms)
    assert all(v >= 0 for v in result.timing_ms.values())
    assert result.timing_ms["total"] >= result.timing_ms["decode_extract"]


def test_unreachable_min_inliers_means_no_transform(
    index: VisualIndex, warped_query: bytes
) -> None:
    verification = VerificationOptions(min_inliers=10_000)
    options = SearchOptions(verify="ransac", verification=verification, chamfer="off")
    result = index.search(warped_query, options)
    assert result.hits[0].image_id == _name(102)  # bag-of-words order still finds it
    assert all(h.query_from_db is None and h.num_inliers == 0 for h in result.hits)
    # The edges still confirm the pose its matches suggest: a hit verified by its edges,
    # ranked as one with `min_inliers` inliers, by its edge score.
    rescued = index.search(warped_query, replace(options, chamfer="rescue"))
    top = rescued.hits[0]
    assert top.image_id == _name(102) and top.verified and top.verified_by == "edges"
    assert 10_000.4 <= top.score <= 10_001  # min_inliers + an edge score of at least 0.4
    assert 0 < top.num_inliers < 10_000 and top.polygon is not None
    assert not any(h.verified for h in rescued.hits[1:])
    assert "chamfer" in rescued.timing_ms and "chamfer" not in result.timing_ms


def test_search_features_equals_search(index: VisualIndex, warped_query: bytes) -> None:
    options = SearchOptions(verify="hough")
    by_bytes = index.search(warped_query, options)
    by_features = index.search_features(index.extract(warped_query), options)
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


def test_roi_search_uses_only_the_features_inside_it(
    index: VisualIndex, two_scene_query: bytes, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen = []
    original = candidates_module.verify_matches

    def spy(method, query, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003, ANN202
        seen.append(np.array(query.keypoints))
        return original(method, query, *args, **kwargs)

    monkeypatch.setattr(candidates_module, "verify_matches", spy)
    roi = (330.0, 5.0, 640.0, 235.0)
    features = index.extract(two_scene_query)
    result = index.search(two_scene_query, SearchOptions(verify="ransac"), roi=roi)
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
def test_roi_selects_which_object_is_searched(
    index: VisualIndex,
    two_scene_query: bytes,
    roi: tuple[float, float, float, float],
    expected: int,
) -> None:
    for verify in VERIFY_MODES:
        result = index.search(two_scene_query, SearchOptions(verify=verify), roi=roi)
        assert result.hits[0].image_id == _name(expected)


def test_an_empty_roi_finds_nothing(index: VisualIndex, two_scene_query: bytes) -> None:
    result = index.search(two_scene_query, roi=(5, 5, 6, 6))
    assert result.num_query_features == 0 and result.hits == []


# -- index changes and errors ------------------------------------------------------------------
@pytest.fixture
def copy_location(
    index: VisualIndex, backend: str, tmp_path: Path, request: pytest.FixtureRequest
) -> str:
    """A private copy of the shared index on each backend; → its location."""
    if backend == "sqlite":
        copy_index(index, tmp_path / "copy.sqlite").close()
        return str(tmp_path / "copy.sqlite")
    url = request.getfixturevalue("postgres_url")
    copy_index_rows(index.store.url, url)
    return url


def test_a_copy_on_postgresql_answers_as_the_sqlite_index(
    index: VisualIndex, warped_query: bytes, two_scene_query: bytes, postgres_url: str
) -> None:
    """The same index on PostgreSQL ranks and verifies every query alike: same hits, same
    inliers, the same scores up to the order floating-point sums are taken in."""
    copy_index_rows(index.store.url, postgres_url)
    with VisualIndex.open(postgres_url) as copy:
        for verify in VERIFY_MODES:
            for query in (warped_query, two_scene_query):
                options = SearchOptions(verify=verify, top_k=len(SEEDS))
                expected, got = index.search(query, options), copy.search(query, options)
                assert [(h.image_id, h.num_inliers) for h in got.hits] == [
                    (h.image_id, h.num_inliers) for h in expected.hits
                ]
                np.testing.assert_allclose(
                    [h.score for h in got.hits], [h.score for h in expected.hits], rtol=1e-9
                )
        assert copy.stats() | {"index_bytes": None} == index.stats() | {"index_bytes": None}


def test_a_deleted_image_is_never_returned(
    index: VisualIndex, warped_query: bytes, copy_location: str
) -> None:
    copy = VisualIndex.open(copy_location)
    assert copy.search(warped_query).hits[0].image_id == _name(102)
    assert copy.delete(_name(102)) and not copy.delete(_name(102))
    for verify in VERIFY_MODES:
        result = copy.search(warped_query, SearchOptions(verify=verify, top_k=len(SEEDS)))
        assert _name(102) not in [h.image_id for h in result.hits]
        assert len(result.hits) == len(SEEDS) - 1  # every other image, none lost
        assert all(h.query_from_db is None for h in result.hits)
    copy.prepare()  # purges it
    assert _name(102) not in [h.image_id for h in copy.search(warped_query).hits]
    copy.close()


def test_a_search_sees_an_image_added_by_another_instance(copy_location: str) -> None:
    """A reader's snapshot follows writes made through another `VisualIndex` on the index."""
    copy = VisualIndex.open(copy_location)
    reader = VisualIndex.open(copy_location)
    query = encode_png(_warp(textured_scene(250), PERSPECTIVE, (W, H)))
    assert _name(250) not in [h.image_id for h in reader.search(query).hits]
    copy.add(_name(250), encode_png(textured_scene(250)))
    assert reader.search(query).hits[0].image_id == _name(250)
    copy.delete(_name(250))
    assert _name(250) not in [h.image_id for h in reader.search(query).hits]
    reader.close()
    copy.close()


def test_searches_stay_consistent_while_another_thread_writes(copy_location: str) -> None:
    """8 threads search one `VisualIndex` while a writer adds, replaces and deletes other
    images and prepares: each search sees one state of the index (exactly `top_k` live hits,
    the right image first, scores ordered as `order_candidates` orders them)."""
    shared = VisualIndex.open(copy_location)
    top_k = len(SEEDS) - 1  # the writer never deletes the scenes: always more live images
    queries: dict[str, Features] = {
        _name(seed): shared.extract(encode_png(_warp(textured_scene(seed), PERSPECTIVE, (W, H))))
        for seed in (101, 102, 103, 104)
    }
    extras = [
        shared.prepare_entry(f"extra{i}.png", encode_png(textured_scene(200 + i))) for i in range(6)
    ]
    done = threading.Event()
    cycles = [0, 0]  # writes, prepares

    def write() -> None:
        i = 0
        while not done.is_set():
            shared.add_entry(
                replace(extras[i % 6], image_id=f"extra{i % 4}.png")
            )  # new, or a replacement
            shared.delete(f"extra{(i + 2) % 4}.png")
            cycles[0] += 1
            if i % 3 == 1:
                shared.prepare()
                cycles[1] += 1
            i += 1

    def search(worker: int) -> int:
        for n in range(15):
            expected, features = list(queries.items())[(worker + n) % len(queries)]
            verify = "ransac" if n % 5 == 0 else "none"
            options = SearchOptions(top_k=top_k, verify=verify)
            result = shared.search_features(features, options)
            assert len(result.hits) == top_k, [h.image_id for h in result.hits]
            assert result.hits[0].image_id == expected
            _assert_ordered(result, options)
            if verify == "ransac":
                assert result.hits[0].num_inliers >= options.min_inliers
        return 15

    generation = shared.store.generation()
    start = time.perf_counter()
    with ThreadPoolExecutor(9) as pool:
        writer = pool.submit(write)
        try:
            assert sum(f.result() for f in [pool.submit(search, w) for w in range(8)]) == 120
        finally:
            done.set()
        writer.result()
    assert cycles[0] >= 2 and cycles[1] >= 1, cycles  # the writes really interleaved
    assert shared.store.generation() >= generation + 6  # 2 adds, 2 deletes, freeze + compact
    assert time.perf_counter() - start < 30
    shared.close()


def test_opening_an_index_for_search_writes_nothing(
    index: VisualIndex, warped_query: bytes, tmp_path: Path
) -> None:
    path = tmp_path / "read-only.sqlite"
    copy_index(index, path).close()

    def files() -> dict[str, str]:
        return {
            p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(tmp_path.iterdir())
            if p.name.startswith(path.name) and p.stat().st_size
        }

    before = files()
    assert path.name in before
    generation = index.store.generation()
    opened = VisualIndex.open(path)
    for verify in VERIFY_MODES:
        assert opened.search(warped_query, SearchOptions(verify=verify)).hits[0].image_id == _name(
            102
        )
    opened.search(warped_query, roi=(0, 0, 160, 240))
    stats = opened.stats()
    assert stats["generation"] == generation and stats["images"] == len(SEEDS)
    assert stats["prepared_generation"] is not None and stats["added_since_prepare"] == 0
    assert opened.get(_name(102)) is not None and len(opened.page(0, 100)[0]) == len(SEEDS)
    opened.close()
    assert files() == before  # same bytes, and no non-empty WAL left behind
    with closing(sqlite3.connect(path)) as conn:
        assert (
            int(conn.execute("SELECT value FROM meta WHERE key = 'generation'").fetchone()[0])
            == generation
        )


def test_unknown_verification_is_refused(index: VisualIndex, warped_query: bytes) -> None:
    with pytest.raises(ValueError):
        index.search(warped_query, SearchOptions(verify="magic"))
    with pytest.raises(ValueError):
        index.search(warped_query, SearchOptions(matching="magic"))


# -- descriptor codes ------------------------------------------------------------------------
def test_the_index_keeps_a_code_per_feature(index: VisualIndex) -> None:
    tree = index.require_tree()
    assert tree.code is not None
    records = index.store.list_images(0, 100)
    codes = index.store.descriptor_codes([r.pk for r in records])
    geometry = index.store.keypoints([r.pk for r in records])
    for r in records:
        assert codes[r.pk].shape == (r.num_features, tree.code.width)
        assert codes[r.pk].shape[0] == geometry[r.pk][0].shape[0]


@pytest.mark.parametrize("verify", ["ransac", "hough"])
def test_descriptor_matching_finds_more_inliers_than_shared_words(
    index: VisualIndex, warped_query: bytes, verify: str
) -> None:
    by_codes = index.search(
        warped_query, SearchOptions(verify=verify, matching="descriptors")
    ).hits[0]
    by_words = index.search(warped_query, SearchOptions(verify=verify, matching="words")).hits[0]
    assert by_codes.image_id == by_words.image_id == _name(102)
    assert by_codes.num_inliers > by_words.num_inliers
    assert _corner_error(by_codes.query_from_db, PERSPECTIVE) < 3.0


def test_an_index_without_codes_falls_back_to_words(tmp_path: Path, warped_query: bytes) -> None:
    folder = tmp_path / "db"
    write_scenes(folder, SEEDS[:4])
    plain = VisualIndex.create(tmp_path / "plain.sqlite")
    _build(plain, folder, replace(BUILD, descriptor_code=None))
    assert plain.require_tree().code is None
    assert plain.store.descriptor_codes([r.pk for r in plain.store.list_images(0, 10)]) == {}
    default = plain.search(warped_query, SearchOptions())
    words = plain.search(warped_query, SearchOptions(matching="words"))
    assert default.hits[0].image_id == _name(102)
    assert [(h.image_id, h.num_inliers) for h in default.hits] == [
        (h.image_id, h.num_inliers) for h in words.hits
    ]
    plain.close()


def test_bad_query_bytes_raise_image_decode_error(index: VisualIndex) -> None:
    with pytest.raises(ImageDecodeError):
        index.search(b"definitely not an image")


def test_an_index_without_vocabulary_cannot_be_searched(
    tmp_path: Path, warped_query: bytes
) -> None:
    with pytest.raises(IndexStoreError):
        VisualIndex.open(tmp_path / "missing.sqlite")
    assert not (tmp_path / "missing.sqlite").exists()  # opening creates nothing
    empty = VisualIndex.create(tmp_path / "empty.sqlite")
    with pytest.raises(IndexStoreError):
        empty.search(warped_query)
    empty.close()
    with pytest.raises(IndexStoreError):
        VisualIndex.open(tmp_path / "empty.sqlite")
    VisualIndex.open(tmp_path / "empty.sqlite", require_vocabulary=False).close()


def test_a_featureless_query_finds_nothing(index: VisualIndex) -> None:
    result = index.search(
        encode_png(np.full((H, W), 128, np.uint8)), SearchOptions(verify="ransac")
    )
    assert result.hits == [] and result.num_query_features == 0


def test_shortlist_smaller_than_top_k(index: VisualIndex, warped_query: bytes) -> None:
    result = index.search(warped_query, SearchOptions(verify="ransac", top_k=5, shortlist=1))
    assert len(result.hits) == 5
    assert result.hits[0].image_id == _name(102) and result.hits[0].query_from_db is not None
    assert all(h.query_from_db is None for h in result.hits[1:])  # only the shortlist is verified
