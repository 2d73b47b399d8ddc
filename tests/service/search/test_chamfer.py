"""Chamfer verification, pure: a drawn database image, its thumbnail's edge model and
views of it warped by a known homography, on a plain and on a cluttered background."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from synthetic_scenes import textured_scene

from viewfinder.service.search.chamfer import (
    ChamferOptions,
    EdgeModel,
    chamfer_cost,
    edge_model,
    edge_score,
    edge_scores,
    edge_test,
    perturbations,
    query_edges,
)
from viewfinder.service.search.edge_verification import (
    RescueOptions,
    check_edges,
    pose_hypotheses,
    similarity_from_match,
)
from viewfinder.service.search.verification import project_outline

DB_SIZE = (400, 300)  # width, height px
QUERY_SIZE = (520, 400)
#: A view of the database image: rotated, shrunk, with some perspective.
TRUE_POSE = np.array([[0.85, -0.2, 60.0], [0.18, 0.9, 30.0], [2e-4, -1e-4, 1.0]])
OPTIONS = ChamferOptions()


def drawing() -> np.ndarray:
    """A flat drawing: a quadrilateral, a disc and a thick rectangle outline, `(300, 400)`."""
    image = np.full(DB_SIZE[::-1], 235, np.uint8)
    quad = np.array([[60, 60], [190, 40], [220, 150], [90, 200]], np.int32)
    cv2.fillPoly(image, [quad], 40, cv2.LINE_AA)
    cv2.circle(image, (300, 190), 60, 90, -1, cv2.LINE_AA)
    cv2.rectangle(image, (250, 40), (370, 100), 20, 6, cv2.LINE_AA)
    return image


def other_drawing() -> np.ndarray:
    """Another flat drawing of the same size: an ellipse and two glyphs."""
    image = np.full(DB_SIZE[::-1], 235, np.uint8)
    cv2.ellipse(image, (150, 160), (110, 60), 30, 0, 360, 60, -1, cv2.LINE_AA)
    cv2.putText(image, "K7", (220, 140), cv2.FONT_HERSHEY_SIMPLEX, 3, 30, 8, cv2.LINE_AA)
    return image


def thumbnail_model(image: np.ndarray) -> EdgeModel:
    """The edge model of `image` from a 160 px thumbnail, as the index stores one."""
    thumb = cv2.resize(image, (160, 120), interpolation=cv2.INTER_AREA)
    return edge_model(thumb, 160 / image.shape[1], OPTIONS)


def view(image: np.ndarray, background: np.ndarray | None = None) -> np.ndarray:
    """`image` warped by `TRUE_POSE` into the query frame, on a grey or a given background."""
    warped = cv2.warpPerspective(image, TRUE_POSE, QUERY_SIZE, borderValue=128)
    if background is None:
        return warped
    inside = cv2.warpPerspective(np.full(image.shape, 255, np.uint8), TRUE_POSE, QUERY_SIZE)
    return np.where(inside > 128, warped, background).astype(np.uint8)


def moved(pose: np.ndarray, dx: float = 0, dy: float = 0, angle: float = 0, scale: float = 1):
    """`pose` after a similarity of the database frame about its centre."""
    centre = np.array(DB_SIZE) / 2
    c, s = scale * np.cos(np.radians(angle)), scale * np.sin(np.radians(angle))
    similarity = np.eye(3)
    similarity[:2, :2] = [[c, -s], [s, c]]
    similarity[:2, 2] = centre - similarity[:2, :2] @ centre + [dx, dy]
    return pose @ similarity


def test_a_perfect_overlay_scores_one() -> None:
    image = drawing()
    model = edge_model(image, 1.0, OPTIONS)
    edges = query_edges(image, 1.0, None, OPTIONS)
    assert model.size == OPTIONS.max_model_points
    assert edge_score(model, edges, np.eye(3), OPTIONS) == 1.0
    assert chamfer_cost(model, edges, np.eye(3), OPTIONS) < 0.1
    # Every point in the frame, on an edge of the same orientation: the bound is reached.
    assert edge_score(model, edges, moved(np.eye(3), dx=30), OPTIONS) < 0.5


def test_the_chamfer_cost_is_least_at_the_true_pose() -> None:
    model = thumbnail_model(drawing())
    edges = query_edges(view(drawing()), 1.0, None, OPTIONS)
    at_truth = chamfer_cost(model, edges, TRUE_POSE, OPTIONS)
    assert edge_score(model, edges, TRUE_POSE, OPTIONS) > 0.95
    for change in [
        {"dx": 1},
        {"dx": -2},
        {"dy": 2},
        {"dx": 3, "dy": -3},
        {"angle": 2},
        {"angle": -3},
        {"scale": 1.03},
        {"scale": 0.97},
    ]:
        assert chamfer_cost(model, edges, moved(TRUE_POSE, **change), OPTIONS) > at_truth, change


def test_the_true_view_is_edge_verified_in_clutter() -> None:
    edges = query_edges(view(drawing(), textured_scene(3, QUERY_SIZE)), 1.0, None, OPTIONS)
    verdict = edge_test(thumbnail_model(drawing()), edges, TRUE_POSE, OPTIONS)
    assert verdict.verified and verdict.score > 0.9 and verdict.baseline < 0.2


def test_a_cluttered_query_does_not_edge_verify_a_wrong_image() -> None:
    clutter = textured_scene(3, QUERY_SIZE)
    edges = query_edges(view(drawing(), clutter), 1.0, None, OPTIONS)
    wrong = thumbnail_model(other_drawing())
    assert not edge_test(wrong, edges, TRUE_POSE, OPTIONS).verified
    # Nor at any of many poses over the clutter, nor the right image where it is absent.
    rng = np.random.default_rng(1)
    for _ in range(100):
        angle, scale = rng.uniform(-180, 180), rng.uniform(0.5, 1.5)
        pose = moved(np.eye(3), *rng.uniform(-100, 200, 2), angle=angle, scale=scale)
        assert not edge_test(wrong, edges, pose, OPTIONS).verified
    only_clutter = query_edges(clutter, 1.0, None, OPTIONS)
    verdict = edge_test(thumbnail_model(drawing()), only_clutter, TRUE_POSE, OPTIONS)
    assert not verdict.verified and verdict.score < OPTIONS.min_score


def test_scores_of_many_poses_at_once_are_each_pose_s() -> None:
    model = thumbnail_model(drawing())
    edges = query_edges(view(drawing()), 1.0, None, OPTIONS)
    poses = np.stack([moved(TRUE_POSE, dx=d) for d in (0, 2, 5, 400)])
    scores = edge_scores(model, edges, poses, OPTIONS)
    expected = [edge_score(model, edges, p, OPTIONS) for p in poses]
    np.testing.assert_allclose(scores, expected)
    assert scores[-1] == 0.0  # mapped outside the query: every point a miss


def test_the_query_is_compared_at_its_side_and_in_its_frame() -> None:
    image = view(drawing())
    big = cv2.resize(image, (1040, 800), interpolation=cv2.INTER_CUBIC)
    edges = query_edges(big, 2.0, None, OPTIONS)  # a picture at twice the query's pixels
    assert max(edges.distance.shape) == OPTIONS.query_side
    assert edges.scale == pytest.approx(OPTIONS.query_side / QUERY_SIZE[0])
    model = thumbnail_model(drawing())
    assert edge_score(model, edges, TRUE_POSE, OPTIONS) > 0.9
    left = query_edges(image, 1.0, (0.0, 0.0, 200.0, 400.0), OPTIONS)
    assert edge_score(model, left, TRUE_POSE, OPTIONS) < 0.5  # points right of x = 200 miss


def test_perturbations_are_seeded_similarities_of_the_database_frame() -> None:
    model = thumbnail_model(drawing())
    first, again = perturbations(model, OPTIONS), perturbations(model, OPTIONS)
    np.testing.assert_array_equal(first, again)
    assert first.shape == (OPTIONS.num_perturbed, 3, 3)
    linear = first[:, :2, :2]
    scales = np.sqrt(np.linalg.det(linear))
    assert np.all(scales <= OPTIONS.max_scale + 1e-9) and np.all(scales >= 1 / OPTIONS.max_scale)
    np.testing.assert_allclose(linear[:, 0, 0], linear[:, 1, 1])  # similarities
    other = perturbations(model, ChamferOptions(seed=1))
    assert not np.allclose(first, other)


def test_options_are_checked() -> None:
    with pytest.raises(ValueError):
        ChamferOptions(tolerance_px=0)
    with pytest.raises(ValueError):
        ChamferOptions(tolerance_px=9, truncation_px=8)
    with pytest.raises(ValueError):
        ChamferOptions(num_perturbed=1)


def test_one_match_fixes_a_similarity() -> None:
    db = np.array([120.0, 80.0, 10.0, 30.0])
    query = np.array([200.0, 150.0, 15.0, 75.0])  # 1.5 times larger, turned by 45°
    pose = similarity_from_match(query, db)
    np.testing.assert_allclose(pose[:2, :2] @ db[:2] + pose[:2, 2], query[:2])
    c = 1.5 * np.cos(np.radians(45))
    np.testing.assert_allclose(pose[:2, :2], [[c, -c], [c, c]])


def test_a_few_consistent_matches_suggest_the_true_pose() -> None:
    """Keypoints of the drawing carried by a similarity, plus matches that disagree: the
    hypotheses include that similarity, and the check finds it edge-verified."""
    rng = np.random.default_rng(4)
    angle, scale = 20.0, 0.9
    truth = moved(np.eye(3), 40, 30, angle, scale)
    db_keypoints = np.column_stack(
        [rng.uniform(50, 350, (6, 2)), rng.uniform(4, 12, 6), rng.uniform(0, 360, 6)]
    ).astype(np.float32)
    query_keypoints = db_keypoints.copy()
    query_keypoints[:, :2] = db_keypoints[:, :2] @ truth[:2, :2].T + truth[:2, 2]
    query_keypoints[:, 2] *= scale
    query_keypoints[:, 3] = (query_keypoints[:, 3] + angle) % 360
    query_keypoints[4:, :2] = rng.uniform(0, 400, (2, 2))  # two wrong matches
    matches = np.column_stack([np.arange(6), np.arange(6)])
    hypotheses = pose_hypotheses(query_keypoints, db_keypoints, matches, DB_SIZE, RescueOptions())
    corners = project_outline(truth, *DB_SIZE)
    errors = [np.abs(project_outline(h, *DB_SIZE) - corners).max() for h in hypotheses]
    assert min(errors) < 0.5
    image = cv2.warpPerspective(drawing(), truth, QUERY_SIZE, borderValue=128)
    edges = query_edges(image, 1.0, None, OPTIONS)
    points = (query_keypoints[:, :2].astype(float), db_keypoints[:, :2].astype(float))
    check = check_edges(thumbnail_model(drawing()), edges, hypotheses, DB_SIZE, points)
    assert check.verified and check.num_inliers == 4
    assert np.abs(project_outline(check.query_from_db, *DB_SIZE) - corners).max() < 3.0
    assert pose_hypotheses(query_keypoints, db_keypoints, matches[:0], DB_SIZE) == []
