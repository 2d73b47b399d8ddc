"""Generalized Hough verification (Lowe 2004, §7) on synthetic scenes with a known transform."""

from __future__ import annotations

import numpy as np
import pytest
from synthetic_matches import (
    DB_SIZE,
    PERSPECTIVE,
    SIMILARITY,
    assert_recovers,
    corner_error,
    make_scene,
    verify_words,
)

from viewfinder.service.search import hamming_kernel
from viewfinder.service.search.hough import (
    HoughOptions,
    _vote,
    batched_pose_peaks,
    pose_peak,
    verify_hough,
)
from viewfinder.service.search.verification import QueryPoints, VerificationOptions, verify_matches


@pytest.mark.parametrize("truth", [SIMILARITY, PERSPECTIVE], ids=["similarity", "perspective"])
@pytest.mark.parametrize("seed", [0, 1])
def test_recovers_transform_under_half_outliers(truth: np.ndarray, seed: int) -> None:
    scene = make_scene(truth, seed)
    result = verify_hough(
        scene.query_keypoints, scene.db_keypoints, scene.matches, DB_SIZE, HoughOptions()
    )
    assert_recovers(result, scene, truth)


def test_affine_fit_without_refinement_on_similarity() -> None:
    scene = make_scene(SIMILARITY, 2)
    options = HoughOptions(refine_homography=False)
    result = verify_hough(
        scene.query_keypoints, scene.db_keypoints, scene.matches, DB_SIZE, options
    )
    assert result.query_from_db is not None
    np.testing.assert_allclose(result.query_from_db[2], [0.0, 0.0, 1.0])
    assert corner_error(result.query_from_db, SIMILARITY) < 1.0


@pytest.mark.parametrize("angle_deg", [-8.0, 178.0, 345.0])
def test_rotations_across_bin_and_wrap_boundaries(angle_deg: float) -> None:
    a = np.radians(angle_deg)
    truth = np.array(
        [
            [0.8 * np.cos(a), -0.8 * np.sin(a), 300.0],
            [0.8 * np.sin(a), 0.8 * np.cos(a), 250.0],
            [0, 0, 1],
        ]
    )
    scene = make_scene(truth, 6)
    result = verify_hough(
        scene.query_keypoints, scene.db_keypoints, scene.matches, DB_SIZE, HoughOptions()
    )
    assert result.query_from_db is not None
    assert corner_error(result.query_from_db, truth) < 1.0


def test_through_verify() -> None:
    scene = make_scene(PERSPECTIVE, 3)
    result = verify_words(
        "hough",
        scene.query_keypoints,
        scene.query_words,
        scene.db_keypoints,
        scene.db_words,
        DB_SIZE,
    )
    assert result.query_from_db is not None
    assert corner_error(result.query_from_db, PERSPECTIVE) < 1.0


@pytest.mark.parametrize("num", [0, 2])
def test_too_few_matches_is_no_model(num: int) -> None:
    scene = make_scene(SIMILARITY, 4, num=20, outlier_fraction=0.0)
    result = verify_hough(
        scene.query_keypoints, scene.db_keypoints, scene.matches[:num], DB_SIZE, HoughOptions()
    )
    assert result.num_inliers == 0 and result.query_from_db is None
    assert result.inliers.shape == (num,)


def test_bins_below_min_votes_are_no_model() -> None:
    scene = make_scene(SIMILARITY, 4, num=20, outlier_fraction=0.0)
    options = HoughOptions(min_votes=21)
    result = verify_hough(
        scene.query_keypoints, scene.db_keypoints, scene.matches, DB_SIZE, options
    )
    assert result.num_inliers == 0 and result.query_from_db is None


def test_all_random_matches_stay_below_min_inliers() -> None:
    scene = make_scene(SIMILARITY, 5, num=500, outlier_fraction=1.0)
    result = verify_hough(
        scene.query_keypoints, scene.db_keypoints, scene.matches, DB_SIZE, HoughOptions()
    )
    assert result.num_inliers < VerificationOptions().min_inliers


def test_scale_changes_beyond_limit_do_not_vote() -> None:
    scene = make_scene(SIMILARITY, 7, outlier_fraction=0.0)
    query_keypoints = scene.query_keypoints.copy()
    query_keypoints[:, 2] *= 1000.0  # every match now predicts a ×1500 scale change
    result = verify_hough(
        query_keypoints, scene.db_keypoints, scene.matches, DB_SIZE, HoughOptions()
    )
    assert result.num_inliers == 0 and result.query_from_db is None


def test_invalid_keypoint_scales_are_ignored() -> None:
    scene = make_scene(SIMILARITY, 8)
    db_keypoints = scene.db_keypoints.copy()
    db_keypoints[::10, 2] = 0.0  # a zero size predicts no scale
    result = verify_hough(
        scene.query_keypoints, db_keypoints, scene.matches, DB_SIZE, HoughOptions()
    )
    assert result.query_from_db is not None
    assert corner_error(result.query_from_db, SIMILARITY) < 1.0


# -- pose peak: the prefilter before robust fitting -----------------------------------------
@pytest.mark.parametrize("truth", [SIMILARITY, PERSPECTIVE], ids=["similarity", "perspective"])
def test_pose_peak_holds_most_inliers_of_a_moderate_view(truth: np.ndarray) -> None:
    scene = make_scene(truth, 11, num=200, outlier_fraction=0.5)
    peak = pose_peak(scene.query_keypoints, scene.db_keypoints, scene.matches, DB_SIZE)
    assert peak.size >= 0.9 * scene.is_inlier.sum()
    # The fullest bin's matches are the true ones: a consistent group to seed a fit with.
    assert np.all(np.diff(peak) > 0) and scene.is_inlier[peak].mean() >= 0.95


def test_pose_peak_of_random_matches_is_small() -> None:
    scene = make_scene(SIMILARITY, 13, num=100, outlier_fraction=1.0)
    assert (
        pose_peak(scene.query_keypoints, scene.db_keypoints, scene.matches, DB_SIZE).size
        < VerificationOptions().min_inliers
    )


def test_pose_peak_of_no_match_is_zero() -> None:
    scene = make_scene(SIMILARITY, 14, num=30, outlier_fraction=0.0)
    assert (
        pose_peak(
            scene.query_keypoints, scene.db_keypoints, np.empty((0, 2), np.int32), DB_SIZE
        ).size
        == 0
    )


def _peak_of_votes(query, db, matches, size, options) -> np.ndarray:
    """The matches in the fullest bin of `verify_hough`'s own votes (the first of equals)."""
    votes = _vote(
        query[matches[:, 0]].astype(np.float64), db[matches[:, 1]].astype(np.float64), size, options
    )
    if not votes.bin_counts.size:
        return np.zeros(0, np.int64)
    in_peak = np.flatnonzero(votes.bins == int(np.argmax(votes.bin_counts)))
    return np.unique(votes.match_index[in_peak // 16]).astype(np.int64)


@pytest.mark.parametrize("kernel", ["numba", "numpy"])  # the hash table, numpy's reductions
@pytest.mark.parametrize("options", [HoughOptions(), HoughOptions(location_bin_fraction=0.01)])
def test_batched_pose_peaks_are_the_peaks_of_each_images_votes(
    options: HoughOptions, kernel: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(hamming_kernel.KERNEL_VARIABLE, kernel)
    rng = np.random.default_rng(15)
    query = np.column_stack(
        [
            rng.uniform(0, 640, 400),
            rng.uniform(0, 480, 400),
            rng.uniform(1, 20, 400),
            rng.integers(0, 12, 400) * 30.0,
        ]  # angles on bin edges: ties between bins
    ).astype(np.float32)
    query[:5, 2] = [0.0, np.nan, 1e-6, 1e4, 3.0]  # invalid sizes and scales beyond the limit
    candidates = []
    for j in range(30):
        size = (int(rng.integers(100, 900)), int(rng.integers(100, 900)))
        db = np.column_stack(
            [
                rng.uniform(0, size[0], 300),
                rng.uniform(0, size[1], 300),
                rng.uniform(1, 20, 300),
                rng.integers(0, 12, 300) * 30.0,
            ]
        ).astype(np.float32)
        count = [0, 3, 40, 150][j % 4]
        matches = np.column_stack([rng.integers(0, 400, count), rng.integers(0, 300, count)])
        if j % 3 == 0 and count:  # a consistent group: one similarity pose for half of them
            half = matches[: count // 2]
            db[half[:, 1], 2] = query[half[:, 0], 2] / 1.5
            db[half[:, 1], 3] = np.mod(query[half[:, 0], 3] - 60.0, 360.0)
        candidates.append((db, matches, size))
    batched = batched_pose_peaks(query, candidates, options)
    single = [_peak_of_votes(query, db, m, size, options) for db, m, size in candidates]
    assert sum(p.size for p in single) > 20
    assert all(
        np.array_equal(a, b) and a.dtype == b.dtype for a, b in zip(batched, single, strict=True)
    )
    assert batched_pose_peaks(query, [], options) == []


@pytest.mark.parametrize("method", ["ransac", "hough"])
def test_prefilter_skips_the_fit_of_hopeless_matches_only(monkeypatch, method: str) -> None:
    from viewfinder.service.search import hough, verification

    fits = []
    # What each verifier fits: RANSAC's model, or one Hough bin's affine model.
    module, name = (verification, "verify_ransac") if method == "ransac" else (hough, "_fit_peak")
    real = getattr(module, name)
    monkeypatch.setattr(module, name, lambda *a, **k: fits.append(1) or real(*a, **k))
    junk = make_scene(SIMILARITY, 15, num=60, outlier_fraction=1.0)
    assert (
        len(junk.matches)
        >= 12
        > pose_peak(junk.query_keypoints, junk.db_keypoints, junk.matches, DB_SIZE).size
    )
    for prefilter in (True, False):
        fits.clear()
        result = verify_matches(
            method,
            QueryPoints(junk.query_keypoints),
            junk.db_keypoints,
            junk.matches,
            DB_SIZE,
            VerificationOptions(prefilter=prefilter),
        )
        assert (len(fits) == 0) == prefilter  # random matches still fill a few bins of 3 votes
        assert result.inliers.shape == (len(junk.matches),) and result.num_inliers == 0
    good = make_scene(PERSPECTIVE, 16, num=200, outlier_fraction=0.3)
    fits.clear()
    result = verify_matches(
        method, QueryPoints(good.query_keypoints), good.db_keypoints, good.matches, DB_SIZE
    )
    assert len(fits) >= 1 and corner_error(result.query_from_db, PERSPECTIVE) < 1.0
