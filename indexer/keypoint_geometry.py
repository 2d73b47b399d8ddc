"""Each feature's orientation and scale, quantised to 16 bits, as the inverted file keeps
them beside the Hamming signatures for weak geometric consistency (Jégou, Douze & Schmid,
ECCV 2008, §5): a vote between a query and a database feature then knows their angle
difference and log-scale ratio without reading the database image's keypoints.

A code holds the angle in its high byte (`round(angle · 256 / 360) mod 256`, steps of
1.40625°) and `log2(size)` in its low byte (steps of 1/16 octave from 1 px, clipped to
0…255, so sizes of 1 px to 2^16 px). Keypoints are `(N, 4) float32` rows
`[x, y, size, angle_deg]` (`viewfinder.indexer.features`).
"""

from __future__ import annotations

import numpy as np

#: Angle steps in a full turn (the high byte).
ANGLE_STEPS = 256
#: Scale steps per octave (the low byte).
SCALE_STEPS_PER_OCTAVE = 16


def geometry_codes(keypoints: np.ndarray) -> np.ndarray:
    """`(N,) uint16` codes of `keypoints` `(N, 4)` (see the module docstring)."""
    keypoints = np.asarray(keypoints, np.float64).reshape(-1, 4)
    angle = np.round(keypoints[:, 3] * (ANGLE_STEPS / 360.0)).astype(np.int64) % ANGLE_STEPS
    size = np.maximum(keypoints[:, 2], 1.0)
    scale = np.clip(np.round(np.log2(size) * SCALE_STEPS_PER_OCTAVE), 0, 255).astype(np.int64)
    return (angle << 8 | scale).astype(np.uint16)


def angle_steps(codes: np.ndarray) -> np.ndarray:
    """`(N,) int64`: the angle of each code, in steps of 360° / `ANGLE_STEPS`."""
    return np.asarray(codes, np.int64) >> 8


def scale_steps(codes: np.ndarray) -> np.ndarray:
    """`(N,) int64`: `log2(size)` of each code, in steps of 1 / `SCALE_STEPS_PER_OCTAVE`
    octave."""
    return np.asarray(codes, np.int64) & 0xFF
