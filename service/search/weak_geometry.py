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
    # Scale ratios past ±this many octaves share the outermost bins (views further apart
    # than that seldom match at all).
    max_scale_octaves: float = 4.0
    # An image's peak is the fullest run of this many adjacent bins (circular for angles),
    # so that a transform near a bin edge is not split in two.
    peak_width: int = 2
    # One joint (angle, scale) histogram, its fullest `peak_width` × `peak_width` window
    # the score, instead of the smaller of the two marginal peaks (Jégou et al.'s WGC).
    joint: bool = False

    def __post_init__(self) -> None:
        if not 1 <= self.angle_bins <= ANGLE_STEPS:
            raise ValueError(f"angle_bins must be in 1..{ANGLE_STEPS}, got {self.angle_bins}")
        if not self.scale_bin_octaves > 0 or not self.max_scale_octaves > 0:
            raise ValueError("scale_bin_octaves and max_scale_octaves must be positive")
        if self.peak_width < 1:
            raise ValueError(f"peak_width must be at least 1, got {self.peak_width}")

    @property
    def scale_step(self) -> int:
        """Scale steps of `keypoint_geometry` per bin (at least 1)."""
        return max(1, int(round(self.scale_bin_octaves * SCALE_STEPS_PER_OCTAVE)))

    @property
    def half_scale_bins(self) -> int:
        """Bins of the log-scale ratio on each side of 1 (at least 1)."""
        steps = self.max_scale_octaves * SCALE_STEPS_PER_OCTAVE
        return max(1, int(np.ceil(steps / self.scale_step)))

    @property
    def scale_bins(self) -> int:
        """Bins of the log-scale ratio: `half_scale_bins` on each side."""
        return 2 * self.half_scale_bins


def vote_bins(
    query_codes: np.ndarray, db_codes: np.ndarray, options: WeakGeometryOptions
) -> tuple[np.ndarray, np.ndarray]:
    """The angle bin and the scale bin `(V,) int64` of each vote, from the geometry codes
    `(V,) uint16` of its query feature and its database feature."""
    turn = (angle_steps(query_codes) - angle_steps(db_codes)) % ANGLE_STEPS
    angle = turn * options.angle_bins // ANGLE_STEPS
    ratio = scale_steps(query_codes) - scale_steps(db_codes)  # −255 … 255
    half = options.half_scale_bins
    scale = np.clip(np.floor_divide(ratio, options.scale_step) + half, 0, 2 * half - 1)
    return angle, scale


@dataclass(frozen=True)
class GeometricVotes:
    """Votes with their geometry: each vote's image pk `(V,) int64`, weight `(V,) float64`
    (≥ 0) and the angle and scale codes `(V,) uint16` of its query and database features.
    Binning waits until a caller asks for some images: a ranking scores its best few
    exactly (`scores_of`), the pre-verification vote counts a candidate list
    (`counts_of`)."""

    pks: np.ndarray
    weights: np.ndarray
    query_codes: np.ndarray
    db_codes: np.ndarray
    options: WeakGeometryOptions

    def totals(self, size: int) -> np.ndarray:
        """`(size,) float64`: the weight of every pk's votes, an upper bound of its weakly
        consistent score."""
        return np.bincount(self.pks, self.weights, minlength=size)[:size]

    def scores_of(self, candidates: np.ndarray) -> np.ndarray:
        """`(K,) float64`: each candidate pk's weakly consistent score (`consistent_scores`;
        0 without votes)."""
        return self._consistent(candidates, self.weights)

    def counts_of(self, candidates: np.ndarray) -> np.ndarray:
        """`(K,) int64`: for each candidate pk, how many of its votes agree on one angle
        and one scale difference, every vote counted once; 0 without votes."""
        return np.rint(self._consistent(candidates, None)).astype(np.int64)

    def _consistent(self, candidates: np.ndarray, weights: np.ndarray | None) -> np.ndarray:
        candidates = np.asarray(candidates, np.int64)
        out = np.zeros(candidates.size)
        if not candidates.size or not self.pks.size:
            return out
        top = int(max(self.pks.max(), candidates.max())) + 1
        slot = np.full(top, -1, np.int64)
        slot[candidates] = np.arange(candidates.size)
        index = slot[self.pks]
        mine = np.flatnonzero(index >= 0)
        angle, scale = vote_bins(self.query_codes[mine], self.db_codes[mine], self.options)
        votes = np.ones(mine.size) if weights is None else weights[mine]
        images, scores = consistent_scores(index[mine], votes, angle, scale, self.options)
        out[images] = scores
        return out


def consistent_scores(
    image: np.ndarray,
    votes: np.ndarray,
    angle: np.ndarray,
    scale: np.ndarray,
    options: WeakGeometryOptions,
) -> tuple[np.ndarray, np.ndarray]:
    """Each voted image's weakly consistent score: `(images (U,) int64` ascending, `scores
    (U,) float64)` from the `(V,)` image of each vote (non-negative ints, as image pks
    are), its weight and its bins (`vote_bins`). An image's score is `min(peak of its angle
    histogram, peak of its scale histogram)`, a peak being the fullest `options.peak_width`
    adjacent bins. The images are numbered through a dense table of the largest pk, not a
    sort: the cost is linear in the votes and the pks."""
    if not votes.size:
        return np.zeros(0, np.int64), np.zeros(0)
    image = np.asarray(image, np.int64)
    touched = np.zeros(int(image.max()) + 1, bool)
    touched[image] = True
    images = np.flatnonzero(touched)
    compact = (np.cumsum(touched) - 1)[image]
    count = images.size
    if options.joint:
        return images, _joint_peaks(compact, count, votes, angle, scale, options)
    # Bins by rows, images by columns: the peaks are element-wise maxima of whole rows.
    by_angle = np.bincount(
        angle * count + compact, votes, minlength=options.angle_bins * count
    ).reshape(options.angle_bins, count)
    by_scale = np.bincount(
        scale * count + compact, votes, minlength=options.scale_bins * count
    ).reshape(options.scale_bins, count)
    return images, np.minimum(
        _peaks(by_angle, options.peak_width, circular=True),
        _peaks(by_scale, options.peak_width, circular=False),
    )


def _joint_peaks(
    compact: np.ndarray,
    count: int,
    votes: np.ndarray,
    angle: np.ndarray,
    scale: np.ndarray,
    options: WeakGeometryOptions,
) -> np.ndarray:
    """`(count,)`: the fullest `peak_width` × `peak_width` window (circular in angle) of
    each image's joint (angle, scale) histogram."""
    bins = options.angle_bins * options.scale_bins
    joint = np.bincount(
        (angle * options.scale_bins + scale) * count + compact, votes, minlength=bins * count
    ).reshape(options.angle_bins, options.scale_bins, count)
    width = min(options.peak_width, options.angle_bins)
    windows = joint.copy()
    for k in range(1, width):
        windows += np.roll(joint, -k, axis=0)
    scale_width = min(options.peak_width, options.scale_bins)
    summed = windows[:, : options.scale_bins - scale_width + 1].copy()
    for k in range(1, scale_width):
        summed += windows[:, k : options.scale_bins - scale_width + 1 + k]
    return summed.reshape(-1, count).max(axis=0)


def _peaks(histograms: np.ndarray, width: int, circular: bool) -> np.ndarray:
    """`(U,)`: the largest sum of `width` adjacent bins (rows) of each column of `(B, U)`
    (of all of them when `width ≥ B`)."""
    bins = histograms.shape[0]
    width = min(width, bins)
    if width == bins:
        return histograms.sum(axis=0)
    if circular:
        windows = histograms.copy()
        for k in range(1, width):
            windows += np.roll(histograms, -k, axis=0)
    else:
        windows = histograms[: bins - width + 1].copy()
        for k in range(1, width):
            windows += histograms[k : bins - width + 1 + k]
    return windows.max(axis=0)


def codes_in_query(codes: np.ndarray, points: np.ndarray, query_from_db: np.ndarray) -> np.ndarray:
    """Geometry codes `(N,) uint16` of database features at `points` `(N, 2)` (database
    px) carried into the query's frame by `query_from_db` `(3, 3)`: each angle turned and
    each scale multiplied by the transform's local rotation and scale at its point (the
    Jacobian of the homography there; angles as in `hough`: `θ = angle_q − angle_d`)."""
    h = np.asarray(query_from_db, np.float64)
    x, y = np.asarray(points, np.float64).reshape(-1, 2).T
    w = h[2, 0] * x + h[2, 1] * y + h[2, 2]
    u = (h[0, 0] * x + h[0, 1] * y + h[0, 2]) / w
    v = (h[1, 0] * x + h[1, 1] * y + h[1, 2]) / w
    j00, j01 = (h[0, 0] - u * h[2, 0]) / w, (h[0, 1] - u * h[2, 1]) / w
    j10, j11 = (h[1, 0] - v * h[2, 0]) / w, (h[1, 1] - v * h[2, 1]) / w
    rotation = np.arctan2(j10 - j01, j00 + j11)  # the rotation closest to the Jacobian
    scale = np.sqrt(np.abs(j00 * j11 - j01 * j10))
    turn = np.round(rotation * (ANGLE_STEPS / (2 * np.pi))).astype(np.int64)
    octaves = np.round(np.log2(np.maximum(scale, 1e-6)) * SCALE_STEPS_PER_OCTAVE)
    angle = (angle_steps(codes) + turn) % ANGLE_STEPS
    size = np.clip(scale_steps(codes) + octaves.astype(np.int64), 0, 255)
    return (angle << 8 | size).astype(np.uint16)
