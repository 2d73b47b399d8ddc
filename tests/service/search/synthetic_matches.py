"""Synthetic keypoint matches with a known transform: db keypoints with unique words mapped
into a query, noise and outliers, for the verification tests."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from viewfinder.service.search.matching import tentative_matches
from viewfinder.service.search.verification import (
    QueryPoints,
    Verification,
    VerificationOptions,
    VerifyMode,
    project_outline,
    verify_matches,
)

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
    jac = (
        query_from_db[None, :2, :2] - query_xy[:, :, None] * query_from_db[None, 2:3, :2]
    ) / mapped[:, 2, None, None]
    local_scale = np.sqrt(np.abs(np.linalg.det(jac)))
    local_rotation = np.degrees(
        np.arctan2(jac[:, 1, 0] - jac[:, 0, 1], jac[:, 0, 0] + jac[:, 1, 1])
    )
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
    return Scene(
        query_keypoints, words[order], db_keypoints, words, matches, is_inlier[matches[:, 1]]
    )


def corner_error(estimate: np.ndarray, truth: np.ndarray) -> float:
    """Largest distance between the db outlines mapped by the two transforms; px."""
    return float(
        np.linalg.norm(
            project_outline(estimate, *DB_SIZE) - project_outline(truth, *DB_SIZE), axis=1
        ).max()
    )


def assert_recovers(result, scene: Scene, truth: np.ndarray) -> None:
    """`result` (a `Verification` of `scene`) found `truth` within 1 px at the corners and
    told `scene`'s inliers from its outliers."""
    assert result.query_from_db is not None
    assert corner_error(result.query_from_db, truth) < 1.0
    num_true = int(scene.is_inlier.sum())
    assert abs(result.num_inliers - num_true) <= 0.02 * num_true
    assert np.mean(result.inliers == scene.is_inlier) > 0.98


def verify_words(
    mode: VerifyMode | str,
    query_keypoints: np.ndarray,
    query_words: np.ndarray,
    db_keypoints: np.ndarray,
    db_words: np.ndarray,
    db_size: tuple[float, float],
    options: VerificationOptions = VerificationOptions(),
) -> Verification:
    """`verify_matches` on the tentative matches of shared visual words (the inlier mask
    runs over `tentative_matches(query_words, db_words, options.matching)`)."""
    matches = tentative_matches(query_words, db_words, options.matching)
    return verify_matches(
        mode, QueryPoints(query_keypoints), db_keypoints, matches, db_size, options
    )
