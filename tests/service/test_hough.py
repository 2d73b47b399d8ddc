"""Generalized Hough verification (Lowe 2004, §7) on synthetic scenes with a known transform."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pytest

from service.hough import HoughOptions, verify_hough
from service.matching import tentative_matches
from service.verification import VerificationOptions, project_outline, verify

DB_SIZE = (640, 480)
SIMILARITY = np.array(  # rotation 30°, scale 1.5, translation (150, -60)
    [
        [1.5 * np.cos(np.pi / 6), -1.5 * np.sin(np.pi / 6), 150.0],
        [1.5 * np.sin(np.pi / 6), 1.5 * np.cos(np.pi / 6), -60.0],
        [0.0, 0.0, 1.0],
    ]
)
PERSPECTIVE = np.array([[0.92, 0.06, 25.0], [-0.04, 1.03, 15.0], [1.5e-4, -1.0e-4, 1.0]])


class Scene(NamedTuple):
    query_keypoints: np.ndarray  # (N, 4) float32
    query_words: np.ndarray  # (N,) int32
    db_keypoints: np.ndarray  # (N, 4) float32
    db_words: np.ndarray  # (N,) int32
    matches: np.ndarray  # (N, 2) int32
    is_inlier: np.ndarray  # (N,) bool over matches


def make_scene(
    query_from_db: np.ndarray, seed: int, num: int = 400, outlier_fraction: float = 0.5
) -> Scene:
    """Random db keypoints with unique words, mapped into the query by `query_from_db`
    (scale and angle from the local similarity of the map), 0.3 px noise, and a fraction
    of the query keypoints replaced by random ones."""
    rng = np.random.default_rng(seed)
    db_xy = rng.uniform((0, 0), DB_SIZE, (num, 2))
    db_scale = rng.uniform(2, 20, num)
    db_angle = rng.uniform(0, 360, num)

    mapped = np.c_[db_xy, np.ones(num)] @ query_from_db.T
    query_xy = mapped[:, :2] / mapped[:, 2:]
    jac = (query_from_db[None, :2, :2] - query_xy[:, :, None] * query_from_db[None, 2:3, :2]) / mapped[:, 2, None, None]
    local_scale = np.sqrt(np.abs(np.linalg.det(jac)))
    local_rotation = np.degrees(np.arctan2(jac[:, 1, 0] - jac[:, 0, 1], jac[:, 0, 0] + jac[:, 1, 1]))
    query_xy = query_xy + rng.normal(0, 0.3, (num, 2))
    query_scale = db_scale * local_scale
    query_angle = np.mod(db_angle + local_rotation, 360)

    outliers = rng.permutation(num)[: int(round(outlier_fraction * num))]
    outline = project_outline(query_from_db, *DB_SIZE)
    query_xy[outliers] = rng.uniform(outline.min(0), outline.max(0), (len(outliers), 2))
    query_scale[outliers] = rng.uniform(2, 30, len(outliers))
    query_angle[outliers] = rng.uniform(0, 360, len(outliers))

    words = rng.permutation(10 * num)[:num].astype(np.int32)
    order = rng.permutation(num)  # query keypoints in another order than the db ones
    query_keypoints = np.c_[query_xy, query_scale, query_angle].astype(np.float32)[order]
    db_keypoints = np.c_[db_xy, db_scale, db_angle].astype(np.float32)
    matches = tentative_matches(words[order], words)
    is_inlier = np.ones(num, dtype=bool)
    is_inlier[outliers] = False
    return Scene(query_keypoints, words[order], db_keypoints, words, matches, is_inlier[matches[:, 1]])


def corner_error(estimate: np.ndarray, truth: np.ndarray) -> float:
    """Largest distance between the db outlines mapped by the two transforms; px."""
    return float(np.linalg.norm(project_outline(estimate, *DB_SIZE) - project_outline(truth, *DB_SIZE), axis=1).max())


@pytest.mark.parametrize("truth", [SIMILARITY, PERSPECTIVE], ids=["similarity", "perspective"])
@pytest.mark.parametrize("seed", [0, 1])
def test_recovers_transform_under_half_outliers(truth: np.ndarray, seed: int) -> None:
    scene = make_scene(truth, seed)
    result = verify_hough(scene.query_keypoints, scene.db_keypoints, scene.matches, DB_SIZE, HoughOptions())
    assert result.query_from_db is not None
    assert corner_error(result.query_from_db, truth) < 1.0
    num_true = int(scene.is_inlier.sum())
    assert abs(result.num_inliers - num_true) <= 0.02 * num_true
    assert np.mean(result.inliers == scene.is_inlier) > 0.98


def test_affine_fit_without_refinement_on_similarity() -> None:
    scene = make_scene(SIMILARITY, 2)
    options = HoughOptions(refine_homography=False)
    result = verify_hough(scene.query_keypoints, scene.db_keypoints, scene.matches, DB_SIZE, options)
    assert result.query_from_db is not None
    np.testing.assert_allclose(result.query_from_db[2], [0.0, 0.0, 1.0])
    assert corner_error(result.query_from_db, SIMILARITY) < 1.0


@pytest.mark.parametrize("angle_deg", [-8.0, 178.0, 345.0])
def test_rotations_across_bin_and_wrap_boundaries(angle_deg: float) -> None:
    a = np.radians(angle_deg)
    truth = np.array([[0.8 * np.cos(a), -0.8 * np.sin(a), 300.0], [0.8 * np.sin(a), 0.8 * np.cos(a), 250.0], [0, 0, 1]])
    scene = make_scene(truth, 6)
    result = verify_hough(scene.query_keypoints, scene.db_keypoints, scene.matches, DB_SIZE, HoughOptions())
    assert result.query_from_db is not None
    assert corner_error(result.query_from_db, truth) < 1.0


def test_through_verify() -> None:
    scene = make_scene(PERSPECTIVE, 3)
    result = verify("hough", scene.query_keypoints, scene.query_words, scene.db_keypoints, scene.db_words, DB_SIZE)
    assert result.query_from_db is not None
    assert corner_error(result.query_from_db, PERSPECTIVE) < 1.0


@pytest.mark.parametrize("num", [0, 2])
def test_too_few_matches_is_no_model(num: int) -> None:
    scene = make_scene(SIMILARITY, 4, num=20, outlier_fraction=0.0)
    result = verify_hough(scene.query_keypoints, scene.db_keypoints, scene.matches[:num], DB_SIZE, HoughOptions())
    assert result.num_inliers == 0 and result.query_from_db is None
    assert result.inliers.shape == (num,)


def test_bins_below_min_votes_are_no_model() -> None:
    scene = make_scene(SIMILARITY, 4, num=20, outlier_fraction=0.0)
    options = HoughOptions(min_votes=21)
    result = verify_hough(scene.query_keypoints, scene.db_keypoints, scene.matches, DB_SIZE, options)
    assert result.num_inliers == 0 and result.query_from_db is None


def test_all_random_matches_stay_below_min_inliers() -> None:
    scene = make_scene(SIMILARITY, 5, num=500, outlier_fraction=1.0)
    result = verify_hough(scene.query_keypoints, scene.db_keypoints, scene.matches, DB_SIZE, HoughOptions())
    assert result.num_inliers < VerificationOptions().min_inliers


def test_scale_changes_beyond_limit_do_not_vote() -> None:
    scene = make_scene(SIMILARITY, 7, outlier_fraction=0.0)
    query_keypoints = scene.query_keypoints.copy()
    query_keypoints[:, 2] *= 1000.0  # every match now predicts a ×1500 scale change
    result = verify_hough(query_keypoints, scene.db_keypoints, scene.matches, DB_SIZE, HoughOptions())
    assert result.num_inliers == 0 and result.query_from_db is None


def test_invalid_keypoint_scales_are_ignored() -> None:
    scene = make_scene(SIMILARITY, 8)
    db_keypoints = scene.db_keypoints.copy()
    db_keypoints[::10, 2] = 0.0  # a zero size predicts no scale
    result = verify_hough(scene.query_keypoints, db_keypoints, scene.matches, DB_SIZE, HoughOptions())
    assert result.query_from_db is not None
    assert corner_error(result.query_from_db, SIMILARITY) < 1.0
