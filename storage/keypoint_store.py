"""Packing of per-image keypoint geometry and visual words into one blob."""

from __future__ import annotations

import numpy as np

#: One keypoint record: position (px), scale (px), angle (degrees), visual word.
KEYPOINT_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("scale", "<f2"), ("angle", "<f2"),
                           ("word", "<i4")])


def pack_keypoints(keypoints: np.ndarray, words: np.ndarray) -> bytes:
    """`(N, 4) float32` geometry and `(N,) int32` words → bytes (16 bytes per keypoint)."""
    if keypoints.shape[0] != words.shape[0]:
        raise ValueError("keypoints and words differ in length")
    records = np.empty(keypoints.shape[0], KEYPOINT_DTYPE)
    records["x"], records["y"] = keypoints[:, 0], keypoints[:, 1]
    records["scale"], records["angle"] = keypoints[:, 2], keypoints[:, 3]
    records["word"] = words
    return records.tobytes()


def unpack_keypoints(data: bytes) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of `pack_keypoints`: `(N, 4) float32` geometry and `(N,) int32` words."""
    records = np.frombuffer(data, KEYPOINT_DTYPE)
    geometry = np.stack([records["x"], records["y"], records["scale"].astype(np.float32),
                         records["angle"].astype(np.float32)], axis=1).astype(np.float32)
    return geometry, records["word"].astype(np.int32)
