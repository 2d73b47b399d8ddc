"""Tests for the chamfer stage's ranking rule (`service/search/edge_stage.py`) with the
re-ranking of `hits.order_candidates`."""

from __future__ import annotations

import numpy as np

from viewfinder.service.search.chamfer import EdgeVerdict
from viewfinder.service.search.edge_stage import EdgeStage
from viewfinder.service.search.edge_verification import ChamferMode, EdgeCheck, EdgeOptions
from viewfinder.service.search.hits import order_candidates
from viewfinder.service.search.verification import Verification

MIN_INLIERS = 12


def _model(num_inliers: int, num_matches: int = 40) -> Verification:
    inliers = np.zeros(num_matches, dtype=bool)
    inliers[:num_inliers] = True
    return Verification(num_inliers, np.eye(3), inliers)


def _check(score: float, verified: bool) -> EdgeCheck:
    return EdgeCheck(np.eye(3), EdgeVerdict(score, 0.1, 0.02, verified), num_inliers=4)


def test_edge_verified_hits_rank_after_keypoints_before_weak_models() -> None:
    """A hit verified by its edges alone ranks as `min_inliers` inliers plus its edge score:
    after a hit with more keypoint inliers, before an unverified candidate whose model kept
    weak inliers; a hit that fails its confirmation and a rescue that fails rank among the
    unverified (the failed rescue by its weak inliers, the failed confirmation by its
    bag-of-words score, as a candidate with no model)."""
    # Bag-of-words order: no model, failed confirmation, rescued by edges, weak model,
    # failed rescue with a weak model, verified by keypoints.
    pks = np.arange(6, dtype=np.int64)
    bow = np.array([0.9, 0.8, 0.7, 0.6, 0.5, 0.4])
    found = {
        0: Verification.none(5),
        1: _model(14),
        2: Verification.none(15),
        3: Verification.none(30, weak_inliers=10),
        4: Verification.none(30, weak_inliers=9),
        5: _model(20),
    }
    stage = EdgeStage(
        ChamferMode.ALL,
        EdgeOptions(),
        MIN_INLIERS,
        np.zeros((8, 8), np.uint8),
        1.0,
        (0.0, 0.0, 8.0, 8.0),
    )
    stage.add({1: _check(0.2, False), 2: _check(0.5, True), 4: _check(0.3, False)}, [1], [2, 4])

    keypoint_inliers = np.array([found[pk].num_inliers for pk in pks.tolist()], np.int64)
    weak = np.array([found[pk].weak_inliers for pk in pks.tolist()], np.int64)
    ranked = stage.ranked_inliers(pks, keypoint_inliers, found)
    tiebreaks = stage.tiebreaks(pks, bow, found)
    order, score = order_candidates(tiebreaks, ranked, MIN_INLIERS, weak)

    assert ranked.tolist() == [0, 0, MIN_INLIERS, 0, 0, 20]
    assert order.tolist() == [5, 2, 3, 4, 0, 1]
    np.testing.assert_allclose(score, [0.9, 0.8, MIN_INLIERS + 0.5, 0.6, 0.5, 20.4])
    assert [stage.verified_by(pk, found[pk]) for pk in order.tolist()] == [
        "keypoints",
        "edges",
        None,
        None,
        None,
        None,
    ]
