"""Shared verification helpers: outlines, plausibility, refinement and the dispatcher."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image
from synthetic_matches import SIMILARITY, make_scene, verify_words

from viewfinder.service.search.hough import verify_hough
from viewfinder.service.search.ransac import verify_ransac
from viewfinder.service.search.verification import (
    PlausibilityOptions,
    QueryPoints,
    Verification,
    VerificationOptions,
    is_plausible,
    project_outline,
    project_points,
    refine_homography,
    reprojection_errors,
    verify_matches,
)

DB_SIZE = (640, 480)
PERSPECTIVE = np.array([[0.92, 0.06, 25.0], [-0.04, 1.03, 15.0], [1.5e-4, -1.0e-4, 1.0]])
OXFORD = Path(__file__).resolve().parents[3] / "shared" / "benchmarks" / "oxford-affine"


def _similar_pair(
    num: int, num_inliers: int, seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Query and db keypoints with unique shared words; the first `num_inliers` follow a
    rotation by 20° and a scale of 1.2, the rest are random."""
    rng = np.random.default_rng(seed)
    db = np.c_[
        rng.uniform((0, 0), DB_SIZE, (num, 2)), rng.uniform(2, 20, num), rng.uniform(0, 360, num)
    ]
    a = np.radians(20.0)
    linear = 1.2 * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    query = np.c_[db[:, :2] @ linear.T + (80.0, 40.0), db[:, 2] * 1.2, np.mod(db[:, 3] + 20.0, 360)]
    query[num_inliers:] = np.c_[
        rng.uniform((0, 0), (900, 700), (num - num_inliers, 2)),
        rng.uniform(2, 30, num - num_inliers),
        rng.uniform(0, 360, num - num_inliers),
    ]
    words = np.arange(num, dtype=np.int32)
    return query.astype(np.float32), words, db.astype(np.float32), words


# --- outlines and projection -------------------------------------------------------------


def test_project_outline_identity() -> None:
    outline = project_outline(np.eye(3), 640, 480)
    assert outline.dtype == np.float64
    np.testing.assert_array_equal(outline, [[0, 0], [640, 0], [640, 480], [0, 480]])


def test_project_outline_divides_by_w() -> None:
    h = np.array([[2.0, 0.0, 10.0], [0.0, 2.0, 20.0], [0.001, 0.0, 1.0]])
    outline = project_outline(h, 100, 50)
    np.testing.assert_allclose(
        outline, [[10, 20], [210 / 1.1, 20 / 1.1], [210 / 1.1, 120 / 1.1], [10, 120]]
    )
    corners = np.array([[0, 0], [100, 0], [100, 50], [0, 50]], float)
    np.testing.assert_allclose(project_points(h, corners), outline)


def test_reprojection_errors() -> None:
    db_xy = np.array([[0.0, 0.0], [10.0, 5.0]])
    query_xy = np.array([[3.0, 4.0], [10.0, 5.0]])
    np.testing.assert_allclose(reprojection_errors(np.eye(3), query_xy, db_xy), [5.0, 0.0])
    at_infinity = np.array([[1.0, 0, 0], [0, 1, 0], [-0.1, 0, 1]])  # w = 0 at x = 10
    assert np.isinf(reprojection_errors(at_infinity, query_xy, db_xy)[1])


def test_none_result() -> None:
    result = Verification.none(7)
    assert result.num_inliers == 0 and result.query_from_db is None and not result.found
    assert (
        result.inliers.shape == (7,) and result.inliers.dtype == bool and not result.inliers.any()
    )


# --- plausibility ------------------------------------------------------------------------


@pytest.mark.parametrize(
    "h",
    [np.eye(3), PERSPECTIVE, np.array([[0.3, 0.1, 500.0], [-0.1, 0.3, 200.0], [0.0, 0.0, 1.0]])],
    ids=["identity", "perspective", "shrink"],
)
def test_real_views_are_plausible(h: np.ndarray) -> None:
    assert is_plausible(h, *DB_SIZE)


@pytest.mark.parametrize(
    "h",
    [
        np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),  # collapsed onto a line
        np.diag([1e-3, 1e-3, 1.0]),  # area ratio 1e-6
        np.diag([200.0, 200.0, 1.0]),  # area ratio 4e4
        np.array([[-1.0, 0.0, 640.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),  # mirrored
        np.diag([1.0, 0.02, 1.0]),  # squashed 50:1
        np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1 / 300, 0.0, 1.0]]),  # horizon at x = 300
        np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-0.0025, 0.0, 1.0]]),  # horizon at x = 400
        np.array([[1.0, 0.0, np.nan], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),
        np.zeros((3, 3)),
    ],
    ids=["collapsed", "tiny", "huge", "mirror", "squashed", "horizon", "horizon-2", "nan", "zero"],
)
def test_degenerate_transforms_are_rejected(h: np.ndarray) -> None:
    assert not is_plausible(h, *DB_SIZE)


def test_bowtie_outline_is_rejected() -> None:
    # A homography that swaps two corners of the outline (a self-intersecting quadrilateral).
    src = np.array([[0, 0], [640, 0], [640, 480], [0, 480]], np.float32)
    dst = np.array([[0, 0], [640, 480], [640, 0], [0, 480]], np.float32)
    assert not is_plausible(cv2.getPerspectiveTransform(src, dst), *DB_SIZE)


def test_none_and_bad_shapes_are_rejected() -> None:
    assert not is_plausible(None, *DB_SIZE)
    assert not is_plausible(np.eye(2), *DB_SIZE)
    assert not is_plausible(np.eye(3), 0, 480)


def _plausible_by_numpy(h: np.ndarray, width: float, height: float) -> bool:
    """`is_plausible`'s rule with numpy's matrix products and SVD, for comparison."""
    options = PlausibilityOptions()
    points = np.array([[0, 0, 1], [width, 0, 1], [width, height, 1], [0, height, 1]], float)
    mapped = np.vstack([points, [0.5 * width, 0.5 * height, 1.0]]) @ h.T
    w = mapped[:, 2]
    if not (np.all(w > 0) or np.all(w < 0)) or np.abs(w).min() <= 1e-9 * np.abs(w).max():
        return False
    xy = mapped[:, :2] / w[:, None]
    edges = np.roll(xy[:4], -1, axis=0) - xy[:4]
    turns = edges[:, 0] * np.roll(edges[:, 1], -1) - edges[:, 1] * np.roll(edges[:, 0], -1)
    if not np.all(turns > 0):
        return False
    x, y = xy[:4, 0], xy[:4, 1]
    area = 0.5 * (x @ np.roll(y, -1) - y @ np.roll(x, -1)) / (width * height)
    if not options.min_area_ratio <= area <= options.max_area_ratio:
        return False
    jacobians = (h[None, :2, :2] - xy[:, :, None] * h[None, 2:3, :2]) / w[:, None, None]
    singular = np.linalg.svd(jacobians, compute_uv=False)
    return bool(np.all(singular[:, 1] > 0) and np.all(singular[:, 0] <= 30 * singular[:, 1]))


def test_plausibility_decides_as_numpy_matrix_algebra_does() -> None:
    """Random maps around real views, many of them implausible for one reason or another:
    the scalar arithmetic decides each as numpy's products and SVD do."""
    rng = np.random.default_rng(5)
    decided = []
    for spread in (0.05, 0.3, 1.0):
        for _ in range(400):
            h = np.eye(3) + rng.normal(0, spread, (3, 3)) * [[1, 1, 300], [1, 1, 300], [3e-3] * 3]
            h[2, 2] = 1.0
            decided.append(is_plausible(h, *DB_SIZE))
            assert decided[-1] == _plausible_by_numpy(h, *DB_SIZE)
    assert 0.2 < np.mean(decided) < 0.8


def test_plausibility_bounds_are_options() -> None:
    half = np.diag([0.5, 0.5, 1.0])
    assert is_plausible(half, *DB_SIZE)
    assert not is_plausible(half, *DB_SIZE, PlausibilityOptions(min_area_ratio=0.5))


needs_oxford = pytest.mark.skipif(
    not (OXFORD / "benchmark.json").exists(), reason="Oxford affine benchmark not present"
)


def _oxford_homographies() -> dict[tuple[str, str], np.ndarray]:
    benchmark = json.loads((OXFORD / "benchmark.json").read_text())
    return {
        (pair["src"], pair["dst"]): np.array(pair["H"], dtype=np.float64)
        for pair in benchmark["homographies"]
    }


@needs_oxford
def test_oxford_ground_truth_homographies_are_plausible() -> None:
    for (src, dst), h in _oxford_homographies().items():
        with Image.open(OXFORD / src) as src_image, Image.open(OXFORD / dst) as dst_image:
            src_size, dst_size = src_image.size, dst_image.size
        assert is_plausible(h, *src_size), dst
        assert is_plausible(np.linalg.inv(h), *dst_size), dst


# --- refinement --------------------------------------------------------------------------


def test_refine_homography_polishes_a_rough_model() -> None:
    rng = np.random.default_rng(0)
    db_xy = rng.uniform((0, 0), DB_SIZE, (300, 2))
    query_xy = project_points(PERSPECTIVE, db_xy) + rng.normal(0, 0.3, (300, 2))
    query_xy[200:] = rng.uniform((0, 0), DB_SIZE, (100, 2))
    rough = PERSPECTIVE.copy()
    rough[:2, 2] += (1.5, -1.0)  # 1.8 px off everywhere
    before = reprojection_errors(rough, query_xy, db_xy) < 3.0

    refined, inliers = refine_homography(query_xy, db_xy, rough, 3.0, DB_SIZE, 5)
    assert inliers.sum() >= before.sum()
    assert inliers[:200].all() and inliers[200:].sum() <= 2
    error = np.linalg.norm(
        project_outline(refined, *DB_SIZE) - project_outline(PERSPECTIVE, *DB_SIZE), axis=1
    )
    assert error.max() < 0.5
    assert refined[2, 2] == pytest.approx(1.0)


def test_refine_homography_keeps_a_model_with_too_few_inliers() -> None:
    db_xy = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 100.0], [300.0, 50.0]])
    query_xy = db_xy + (0.0, 0.0)
    query_xy[3] += 50.0
    model, inliers = refine_homography(query_xy, db_xy, np.eye(3), 2.0, DB_SIZE, 3)
    np.testing.assert_array_equal(model, np.eye(3))
    assert inliers.tolist() == [True, True, True, False]


# --- dispatcher --------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["ransac", "hough"])
def test_verify_without_shared_words_is_no_model(method: str) -> None:
    query, _, db, _ = _similar_pair(50, 50, 0)
    result = verify_words(
        method,
        query,
        np.arange(50, dtype=np.int32),
        db,
        np.arange(50, 100, dtype=np.int32),
        DB_SIZE,
    )
    assert result.num_inliers == 0 and result.query_from_db is None and result.inliers.shape == (0,)


@pytest.mark.parametrize("method", ["ransac", "hough"])
def test_verify_with_empty_images_is_no_model(method: str) -> None:
    empty_kp = np.zeros((0, 4), np.float32)
    empty_words = np.zeros(0, np.int32)
    result = verify_words(method, empty_kp, empty_words, empty_kp, empty_words, DB_SIZE)
    assert result.num_inliers == 0 and result.query_from_db is None


@pytest.mark.parametrize("method", ["ransac", "hough"])
def test_verify_all_random_matches_is_no_model(method: str) -> None:
    query, query_words, db, db_words = _similar_pair(600, 0, 1)
    result = verify_words(method, query, query_words, db, db_words, DB_SIZE)
    assert result.num_inliers == 0 and result.query_from_db is None
    assert result.inliers.shape == (600,) and not result.inliers.any()


@pytest.mark.parametrize("method", ["ransac", "hough"])
def test_verify_applies_min_inliers(method: str) -> None:
    # 10 inliers among 40: RANSAC's 4-point samples need an inlier ratio of about 1/6 or
    # more to succeed within max_iters; Hough voting has no such limit.
    query, query_words, db, db_words = _similar_pair(40, 10, 2)
    strict = verify_words(
        method, query, query_words, db, db_words, DB_SIZE, VerificationOptions(min_inliers=12)
    )
    assert strict.num_inliers == 0 and strict.query_from_db is None
    lenient = verify_words(
        method, query, query_words, db, db_words, DB_SIZE, VerificationOptions(min_inliers=8)
    )
    assert lenient.num_inliers == 10 and lenient.inliers[:10].all()


def test_verify_unknown_method_is_misuse() -> None:
    query, query_words, db, db_words = _similar_pair(10, 10, 3)
    with pytest.raises(ValueError):
        verify_words("lmeds", query, query_words, db, db_words, DB_SIZE)


# --- real images -------------------------------------------------------------------------


def _sift(path: Path) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    keypoints, descriptors = cv2.SIFT_create(nfeatures=2000).detectAndCompute(image, None)
    rows = np.array([[k.pt[0], k.pt[1], k.size, k.angle] for k in keypoints], np.float32)
    return rows, descriptors, (image.shape[1], image.shape[0])


@needs_oxford
@pytest.mark.parametrize(("scene", "query_image"), [("graf", "img2.png"), ("boat", "img3.png")])
def test_verifiers_localise_oxford_pairs(scene: str, query_image: str) -> None:
    """Viewpoint change (graf) and zoom + rotation (boat), SIFT ratio-test matches; the
    outline must land within 5 px of the ground truth (the HPatches criterion)."""
    db_kp, db_desc, db_size = _sift(OXFORD / scene / "img1.png")
    query_kp, query_desc, _ = _sift(OXFORD / scene / query_image)
    pairs = cv2.BFMatcher().knnMatch(query_desc, db_desc, k=2)
    matches = np.array(
        [(a.queryIdx, a.trainIdx) for a, b in pairs if a.distance < 0.8 * b.distance], np.int32
    )
    truth = _oxford_homographies()[(f"{scene}/img1.png", f"{scene}/{query_image}")]
    for result in (
        verify_ransac(query_kp, db_kp, matches, db_size),
        verify_hough(query_kp, db_kp, matches, db_size),
    ):
        assert result.query_from_db is not None and result.num_inliers > 0.5 * len(matches)
        error = np.linalg.norm(
            project_outline(result.query_from_db, *db_size) - project_outline(truth, *db_size),
            axis=1,
        )
        assert error.max() < 5.0


def test_a_model_too_weak_to_accept_keeps_its_inliers_as_weak() -> None:
    """9 true matches under a 12-inlier bar: no model is reported, and its inliers are kept
    as `weak_inliers` from `min_weak_inliers` up; none below it, none when it is 0."""
    scene = make_scene(SIMILARITY, 4, num=12, outlier_fraction=0.25)
    query = QueryPoints(scene.query_keypoints)
    args = (query, scene.db_keypoints, scene.matches, DB_SIZE)
    weak = verify_matches("ransac", *args, VerificationOptions(prefilter=False))
    assert not weak.found and weak.num_inliers == 0 and weak.weak_inliers == 9
    for bar in (10, 0):
        options = VerificationOptions(prefilter=False, min_weak_inliers=bar)
        assert verify_matches("ransac", *args, options).weak_inliers == 0
    assert verify_matches("ransac", *args, VerificationOptions(min_inliers=9)).num_inliers == 9


@pytest.mark.parametrize("bad", [{"chunk": 0}, {"prefilter_votes": -1}])
def test_verification_options_refuse_a_chunk_below_one_and_a_negative_bin(bad) -> None:
    with pytest.raises(ValueError):
        VerificationOptions(**bad)
