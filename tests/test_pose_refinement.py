"""`benchmarks/pose_refinement.py`: ECC alignment brings a perturbed pose back to the true one."""

from __future__ import annotations

from types import ModuleType

import cv2
import numpy as np
import pytest
from benchmark_scripts import load_script

#: A moderate perspective map, database pixels → query pixels.
TRUE = np.array([[0.9, 0.08, 30.0], [-0.05, 1.05, 12.0], [1e-4, -5e-5, 1.0]])
#: The same, its translation off by 2 px and its scale by 1 %.
PERTURBED = np.array([[0.909, 0.08, 32.0], [-0.05, 1.06, 10.0], [1e-4, -5e-5, 1.0]])


def _corners_off(estimate: np.ndarray, width: int = 240, height: int = 180) -> float:
    corners = np.array([[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]], float)
    ones = np.c_[corners, np.ones(4)]
    a, b = ones @ estimate.T, ones @ TRUE.T
    return float(np.linalg.norm(a[:, :2] / a[:, 2:] - b[:, :2] / b[:, 2:], axis=1).mean())


@pytest.fixture(scope="module")
def script() -> ModuleType:
    return load_script("pose_refinement")


def test_ecc_aligns_a_textured_image_onto_its_warp(script: ModuleType) -> None:
    rng = np.random.default_rng(1)
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (180, 240)).astype(np.float32), (0, 0), 3)
    database = cv2.normalize(texture, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    query = cv2.warpPerspective(database, TRUE, (320, 240), flags=cv2.INTER_LINEAR)
    aligned, ms = script.ecc(database, query, PERTURBED, 1.0, 1.0)
    assert aligned is not None and ms >= 0
    assert _corners_off(aligned) < 1.0 < 2.0 < _corners_off(PERTURBED)
