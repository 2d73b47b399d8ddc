"""The inlier pairs a verified hit carries (`SearchOptions.return_matches`, `Hit.matches`):
their frames (the original pixels of the query, EXIF orientation applied, and of the
database image), their agreement with the hit's transform and with the demo collection's
known warps, the cap, and None wherever they are not asked for or there is no model."""

from __future__ import annotations

import io
from pathlib import Path

import cv2
import numpy as np
import pytest
from demo_index import BuiltIndex, copy_index
from PIL import Image

from viewfinder.service.evaluation.demo_collection import DemoQuery
from viewfinder.service.search.query import Hit, SearchOptions, SearchResult
from viewfinder.service.search.verification import (
    MAX_INLIER_PAIRS,
    VerificationOptions,
    inlier_pairs,
    reprojection_errors,
)
from viewfinder.service.search.visual_index import VisualIndex

#: The verifiers' inlier tolerance (the same default for both), detection px.
THRESHOLD_PX = VerificationOptions().ransac.threshold_px
assert VerificationOptions().hough.threshold_px == THRESHOLD_PX


@pytest.fixture(scope="module")
def index(built_index: BuiltIndex):
    with VisualIndex.open(built_index.path) as opened:
        yield opened


def _query(built: BuiltIndex, image_id: str) -> DemoQuery:
    return next(q for q in built.collection.queries if q.image_id == image_id)


def _assert_matches_of(hit: Hit, result: SearchResult, tolerance: float) -> np.ndarray:
    """The hit's matches, checked: shape and dtype, inside both images, every query point
    within `tolerance` (query px) of its database point mapped by the hit's transform."""
    assert hit.verified and hit.matches is not None and hit.query_from_db is not None
    matches = hit.matches
    assert matches.dtype == np.float64
    assert matches.shape == (min(hit.num_inliers, MAX_INLIER_PAIRS), 4)
    assert np.all(matches[:, :2] >= -0.5)
    assert np.all(matches[:, :2] <= [result.query_width, result.query_height])
    assert np.all(matches[:, 2:] >= -0.5) and np.all(matches[:, 2:] <= [hit.width, hit.height])
    errors = reprojection_errors(hit.query_from_db, matches[:, :2], matches[:, 2:])
    assert errors.max() < tolerance
    return matches


def _truth_errors(query_from_db: np.ndarray, matches: np.ndarray) -> np.ndarray:
    return reprojection_errors(query_from_db, matches[:, :2], matches[:, 2:])


def test_inlier_pairs_gather_the_inliers_points_and_cap_them_at_an_even_stride() -> None:
    rng = np.random.default_rng(0)
    query = rng.uniform(0, 800, (1500, 4)).astype(np.float32)
    db = rng.uniform(0, 600, (1400, 4)).astype(np.float32)
    matches = np.c_[rng.permutation(1500)[:1300], rng.permutation(1400)[:1300]]
    inliers = np.zeros(1300, bool)
    inliers[::2] = True  # 650 inliers
    pairs = inlier_pairs(query, db, matches[:10], inliers[:10])
    np.testing.assert_array_equal(pairs[:, :2], query[matches[:10:2, 0], :2])
    np.testing.assert_array_equal(pairs[:, 2:], db[matches[:10:2, 1], :2])
    capped = inlier_pairs(query, db, matches, inliers, limit=100)
    assert capped.shape == (100, 4) and capped.dtype == np.float64
    chosen = np.flatnonzero(inliers)[np.linspace(0, 649, 100).astype(int)]
    np.testing.assert_array_equal(capped[:, :2], query[matches[chosen, 0], :2])
    assert len({tuple(row) for row in capped}) == 100  # no pair twice
    assert inlier_pairs(query, db, matches, np.zeros(1300, bool)).shape == (0, 4)


@pytest.mark.parametrize("verify", ["ransac", "hough"])
def test_verified_hits_carry_their_inliers_in_both_images_pixels(
    index: VisualIndex, built_index: BuiltIndex, verify: str
) -> None:
    options = SearchOptions(verify=verify, return_matches=True)
    capped = 0
    for query in built_index.collection.queries:
        result = index.search(query.path.read_bytes(), options)
        top = result.hits[0]
        assert top.image_id == query.image_id
        matches = _assert_matches_of(top, result, THRESHOLD_PX)
        # The known warp agrees: each pair shows the same point of the scene.
        assert np.median(_truth_errors(query.query_from_db, matches)) < 1.0
        capped += top.num_inliers > MAX_INLIER_PAIRS
        assert all(h.matches is None for h in result.hits if not h.verified)
    assert capped  # some photos have more inliers than a hit carries


def test_the_capped_subset_is_deterministic_and_spread(
    index: VisualIndex, built_index: BuiltIndex
) -> None:
    data = _query(built_index, "immunohistochemistry.jpg").path.read_bytes()
    options = SearchOptions(return_matches=True)
    first, again = index.search(data, options).hits[0], index.search(data, options).hits[0]
    assert first.num_inliers > 2 * MAX_INLIER_PAIRS and first.matches is not None
    np.testing.assert_array_equal(first.matches, again.matches)
    # As spread as the image's own keypoints: the subset covers most of the query.
    span = np.ptp(first.matches[:, :2], axis=0)
    result = index.search(data, options)
    assert np.all(span > 0.6 * np.array([result.query_width, result.query_height]))


def test_without_return_matches_no_hit_carries_any(
    index: VisualIndex, built_index: BuiltIndex
) -> None:
    data = _query(built_index, "coins.jpg").path.read_bytes()
    plain = index.search(data, SearchOptions())
    asked = index.search(data, SearchOptions(return_matches=True))
    assert plain.hits[0].verified and all(h.matches is None for h in plain.hits)
    assert [(h.image_id, h.score, h.num_inliers) for h in plain.hits] == [
        (h.image_id, h.score, h.num_inliers) for h in asked.hits
    ]
    unverified = index.search(data, SearchOptions(verify="none", return_matches=True))
    assert all(h.matches is None and not h.verified for h in unverified.hits)


def test_a_shrunk_query_gets_matches_in_its_own_pixels(
    index: VisualIndex, built_index: BuiltIndex
) -> None:
    """A query twice the size, shrunk before extraction (max_side 1024): its matches are in
    its own pixels, not in those it was detected in."""
    query = _query(built_index, "chelsea.jpg")
    image = cv2.imread(str(query.path))
    big = cv2.resize(image, None, fx=2.0, fy=2.0, interpolation=cv2.INTER_CUBIC)
    assert max(big.shape[:2]) > index.feature_options.decode.max_side
    ok, data = cv2.imencode(".png", big)
    assert ok
    result = index.search(data.tobytes(), SearchOptions(return_matches=True))
    assert (result.query_width, result.query_height) == (big.shape[1], big.shape[0])
    top = result.hits[0]
    scale = index.feature_options.decode.max_side / max(big.shape[:2])
    matches = _assert_matches_of(top, result, THRESHOLD_PX / scale)
    upscale = np.array([[2.0, 0, 0.5], [0, 2.0, 0.5], [0, 0, 1]])  # pixel centres
    assert np.median(_truth_errors(upscale @ query.query_from_db, matches)) < 2.0
    assert matches[:, 0].max() > 1.5 * image.shape[1]


def test_an_exif_rotated_query_gets_matches_in_its_upright_pixels(
    index: VisualIndex, built_index: BuiltIndex
) -> None:
    """The pixels stored on their side with EXIF orientation 6 (rotate to view): the
    matches are in the upright image's pixels, the frame of the outline."""
    query = _query(built_index, "astronaut.jpg")
    upright = Image.open(query.path).convert("RGB")
    stored = upright.transpose(Image.Transpose.ROTATE_90)  # 90° counter-clockwise
    exif = Image.Exif()
    exif[0x0112] = 6
    out = io.BytesIO()
    stored.save(out, "JPEG", quality=95, exif=exif.tobytes())
    result = index.search(out.getvalue(), SearchOptions(return_matches=True))
    assert (result.query_width, result.query_height) == upright.size
    matches = _assert_matches_of(result.hits[0], result, THRESHOLD_PX)
    assert np.median(_truth_errors(query.query_from_db, matches)) < 1.0


@pytest.mark.parametrize("verify", ["ransac", "hough"])
def test_expansion_keeps_the_matches_of_every_verified_hit(
    index: VisualIndex, built_index: BuiltIndex, verify: str
) -> None:
    options = SearchOptions(verify=verify, expand=True, return_matches=True)
    for query in built_index.collection.queries[:4]:
        result = index.search(query.path.read_bytes(), options)
        verified = [h for h in result.hits if h.verified]
        assert verified and verified[0].image_id == query.image_id
        for hit in verified:
            _assert_matches_of(hit, result, THRESHOLD_PX)
        assert all(h.matches is None for h in result.hits if not h.verified)


@pytest.fixture
def index_with_copy(built_index: BuiltIndex, tmp_path: Path) -> Path:
    """The demo index plus the warped copy of coins.jpg, indexed as `copy-of-coins`."""
    path = copy_index(built_index.path, tmp_path / "index")
    with VisualIndex.open(path) as index:
        index.add("copy-of-coins", _query(built_index, "coins.jpg").path.read_bytes())
    return path


def test_an_indexed_image_search_gets_matches_in_both_images_pixels(
    index_with_copy: Path, built_index: BuiltIndex
) -> None:
    warp = _query(built_index, "coins.jpg").query_from_db  # coins.jpg → copy-of-coins
    with VisualIndex.open(index_with_copy) as index:
        for verify in ("ransac", "hough"):
            options = SearchOptions(verify=verify, return_matches=True)
            found = index.search_indexed("copy-of-coins", options)
            assert found is not None
            top = found.hits[0]
            assert top.image_id == "coins.jpg"
            matches = _assert_matches_of(top, found, THRESHOLD_PX)
            assert np.median(_truth_errors(warp, matches)) < 1.0
            back = index.search_indexed("coins.jpg", options)
            assert back is not None and back.hits[0].image_id == "copy-of-coins"
            inverse = _assert_matches_of(back.hits[0], back, THRESHOLD_PX)
            assert np.median(_truth_errors(np.linalg.inv(warp), inverse)) < 1.0
