"""Angle and scale codes of keypoints."""

from __future__ import annotations

import numpy as np

from viewfinder.indexer.keypoint_geometry import angle_steps, geometry_codes, scale_steps


def test_codes_hold_the_angle_and_the_log_scale() -> None:
    keypoints = np.array(
        [[0, 0, 1.0, 0.0], [5, 5, 2.0, 90.0], [1, 2, 16.0, 359.9], [3, 3, 0.2, 180.0]],
        np.float32,
    )
    codes = geometry_codes(keypoints)
    assert codes.dtype == np.uint16
    np.testing.assert_array_equal(angle_steps(codes), [0, 64, 0, 128])  # 256 steps a turn
    np.testing.assert_array_equal(scale_steps(codes), [0, 16, 64, 0])  # 16 steps an octave


def test_huge_sizes_are_clipped() -> None:
    codes = geometry_codes(np.array([[0, 0, 1e9, 10.0]], np.float32))
    assert scale_steps(codes)[0] == 255
