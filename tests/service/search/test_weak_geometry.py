"""Weak geometric consistency: vote bins, the peaks of an image's histograms, and codes
carried into the query's frame."""

from __future__ import annotations

import numpy as np
import pytest

from viewfinder.indexer.keypoint_geometry import angle_steps, geometry_codes, scale_steps
from viewfinder.service.search.weak_geometry import (
    WeakGeometryOptions,
    codes_in_query,
    consistent_scores,
    vote_bins,
)


def test_votes_that_agree_on_one_similarity_outscore_scattered_ones() -> None:
    rng = np.random.default_rng(0)
    angle, scale = rng.integers(0, 256, 60), rng.integers(0, 200, 60)
    db = (angle << 8 | scale).astype(np.uint16)
    turned = (((angle + 32) % 256) << 8 | (scale + 8)).astype(np.uint16)  # 45°, ½ octave
    options = WeakGeometryOptions()
    angle, scale = vote_bins(turned, db, options)
    consistent = consistent_scores(np.zeros(60, np.int64), np.ones(60), angle, scale, options)
    angle, scale = vote_bins(rng.integers(0, 2**16, 60).astype(np.uint16), db, options)
    scattered = consistent_scores(np.zeros(60, np.int64), np.ones(60), angle, scale, options)
    assert consistent[1][0] == pytest.approx(60)  # all in one bin of each
    assert scattered[1][0] < 30


def test_an_image_scores_the_smaller_of_its_two_peaks() -> None:
    options = WeakGeometryOptions(angle_bins=4, scale_bin_octaves=1.0, peak_width=1)
    image = np.array([3, 3, 3, 7])
    votes = np.array([1.0, 2.0, 4.0, 5.0])
    angle = np.array([0, 0, 1, 2])
    scale = np.array([5, 6, 6, 0])
    images, scores = consistent_scores(image, votes, angle, scale, options)
    np.testing.assert_array_equal(images, [3, 7])
    # image 3: angle bins {0: 3, 1: 4} → 4; scale bins {5: 1, 6: 6} → 6; min 4.
    np.testing.assert_allclose(scores, [4.0, 5.0])


def test_codes_are_carried_into_the_query_by_the_transforms_rotation_and_scale() -> None:
    theta, s = np.radians(30.0), 2.0
    query_from_db = np.array(
        [
            [s * np.cos(theta), -s * np.sin(theta), 10],
            [s * np.sin(theta), s * np.cos(theta), 5],
            [0, 0, 1],
        ]
    )
    keypoints = np.array([[10, 20, 4.0, 100.0], [50, 60, 8.0, 350.0]], np.float32)
    moved = codes_in_query(geometry_codes(keypoints), keypoints[:, :2], query_from_db)
    expected = geometry_codes(keypoints * [1, 1, s, 1] + [0, 0, 0, 30.0])
    np.testing.assert_array_equal(angle_steps(moved), angle_steps(expected))
    np.testing.assert_array_equal(scale_steps(moved), scale_steps(expected))


def test_the_joint_peak_needs_votes_that_agree_on_both_at_once() -> None:
    options = WeakGeometryOptions(angle_bins=4, scale_bin_octaves=1.0, peak_width=1, joint=True)
    image = np.zeros(4, np.int64)
    votes = np.ones(4)
    # Marginals: angle 0 twice, scale 2 twice; jointly every vote in its own bin.
    scattered = consistent_scores(
        image, votes, np.array([0, 0, 1, 2]), np.array([2, 3, 2, 5]), options
    )
    agreeing = consistent_scores(
        image, votes, np.array([0, 0, 0, 2]), np.array([2, 2, 2, 5]), options
    )
    assert scattered[1][0] == 1.0 and agreeing[1][0] == 3.0
