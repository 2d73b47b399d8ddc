"""Weak geometric consistency (Jégou, Douze & Schmid, ECCV 2008, §5): the votes a database
image receives are binned by the angle difference and the log-scale ratio of their two
features, and the image scores the weight of its fullest angle bin or of its fullest scale
bin, whichever is smaller. Votes that agree on one similarity transform gather in one bin
of each; the scattered votes of repeated patterns and text do not.

It is the pose clustering of the generalised Hough transform (`hough`) cut down to what a
vote in the inverted file knows: each feature's orientation and scale
(`viewfinder.indexer.keypoint_geometry`), not its position. Pure: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from viewfinder.indexer.keypoint_geometry import (
    ANGLE_STEPS,
    SCALE_STEPS_PER_OCTAVE,
    angle_steps,
    scale_steps,
)


@dataclass(frozen=True)
class WeakGeometryOptions:
    """Bins of weak geometric consistency."""

    angle_bins: int = 8  # bins of the angle difference over a full turn
    scale_bin_octaves: float = 0.5  # width of a bin of the log-scale ratio, octaves
    # An image's peak is the fullest run of this many adjacent bins (circular for angles),
    # so that a transform near a bin edge is not split in two.
    peak_width: int = 2

    def __post_init__(self) -> None:
        if not 1 <= self.angle_bins <= ANGLE_STEPS:
            raise ValueError(f"angle_bins must be in 1..{ANGLE_STEPS}, got {self.angle_bins}")
        if not self.scale_bin_octaves > 0:
            raise ValueError("scale_bin_octaves must be positive")
        if self.peak_width < 1:
            raise ValueError(f"peak_width must be at least 1, got {self.peak_width}")

    @property
    def scale_step(self) -> int:
        """Scale steps of `keypoint_geometry` per bin (at least 1)."""
        return max(1, int(round(self.scale_bin_octaves * SCALE_STEPS_PER_OCTAVE)))

    @property
    def scale_bins(self) -> int:
        """Bins of the log-scale ratio: every difference of two 8-bit scale codes."""
        return 2 * (255 // self.scale_step) + 2


def vote_bins(
    query_codes: np.ndarray, db_codes: np.ndarray, options: WeakGeometryOptions
) -> tuple[np.ndarray, np.ndarray]:
    """The angle bin and the scale bin `(V,) int64` of each vote, from the geometry codes
    `(V,) uint16` of its query feature and its database feature."""
    turn = (angle_steps(query_codes) - angle_steps(db_codes)) % ANGLE_STEPS
    angle = turn * options.angle_bins // ANGLE_STEPS
    ratio = scale_steps(query_codes) - scale_steps(db_codes)  # −255 … 255
    scale = np.floor_divide(ratio, options.scale_step) + options.scale_bins // 2
    return angle, scale


def consistent_scores(
    image: np.ndarray,
    votes: np.ndarray,
    angle: np.ndarray,
    scale: np.ndarray,
    options: WeakGeometryOptions,
) -> tuple[np.ndarray, np.ndarray]:
    """Each voted image's weakly consistent score: `(images (U,) int64, scores (U,)
    float64)` from the `(V,)` image of each vote (any non-negative ints), its weight and
    its bins (`vote_bins`). An image's score is `min(peak of its angle histogram, peak of
    its scale histogram)`, a peak being the fullest `options.peak_width` adjacent bins."""
    if not votes.size:
        return np.zeros(0, np.int64), np.zeros(0)
    images, compact = np.unique(image, return_inverse=True)
    count = images.size
    by_angle = np.bincount(
        compact * options.angle_bins + angle, votes, minlength=count * options.angle_bins
    ).reshape(count, options.angle_bins)
    by_scale = np.bincount(
        compact * options.scale_bins + scale, votes, minlength=count * options.scale_bins
    ).reshape(count, options.scale_bins)
    return images, np.minimum(
        _peaks(by_angle, options.peak_width, circular=True),
        _peaks(by_scale, options.peak_width, circular=False),
    )


def _peaks(histograms: np.ndarray, width: int, circular: bool) -> np.ndarray:
    """`(U,)`: the largest sum of `width` adjacent bins of each row of `(U, B)` (of all of
    them when `width ≥ B`)."""
    width = min(width, histograms.shape[1])
    if width == 1:
        return histograms.max(axis=1)
    if circular:
        windows = sum(np.roll(histograms, -k, axis=1) for k in range(width))
    else:
        cumulative = np.cumsum(np.pad(histograms, ((0, 0), (1, 0))), axis=1)
        windows = cumulative[:, width:] - cumulative[:, :-width]
    return windows.max(axis=1)
