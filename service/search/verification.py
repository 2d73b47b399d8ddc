"""Spatial verification of a query against one database image from its tentative
matches: the entry point that dispatches to RANSAC (`viewfinder.service.search.ransac`) or
to Lowe's generalized Hough transform (`viewfinder.service.search.hough`). Conventions
(coordinates, keypoint columns, `query_from_db`, inliers) are stated in
`viewfinder.service.search.geometry`.

Re-ranking by the number of inliers follows Philbin et al., "Object retrieval with large
vocabularies and fast spatial matching", CVPR 2007.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from enum import Enum
from typing import Protocol

import numpy as np

from viewfinder.service.search.descriptor_matching import DescriptorMatchingOptions
from viewfinder.service.search.geometry import (
    PlausibilityOptions,
    Verification,
    is_plausible,
    project_outline,
    project_points,
    refine_homography,
    reprojection_errors,
)
from viewfinder.service.search.hough import HoughOptions, pose_peak, verify_hough
from viewfinder.service.search.matching import MatchingOptions
from viewfinder.service.search.ransac import RansacOptions, verify_ransac

__all__ = [
    "PlausibilityOptions",
    "QueryKeypoints",
    "Verification",
    "VerificationOptions",
    "VerifyMode",
    "inlier_pairs",
    "is_plausible",
    "project_outline",
    "project_points",
    "refine_homography",
    "reprojection_errors",
    "verify_matches",
]


@dataclass(frozen=True)
class VerificationOptions:
    """Options of :func:`verify`."""

    # How tentative matches are formed from shared visual words.
    matching: MatchingOptions = field(default_factory=MatchingOptions)
    # How they are formed from descriptor codes, when the index keeps them.
    descriptor_matching: DescriptorMatchingOptions = field(
        default_factory=DescriptorMatchingOptions
    )
    # Options of the 'ransac' verifier.
    ransac: RansacOptions = field(default_factory=RansacOptions)
    # Options of the 'hough' verifier.
    hough: HoughOptions = field(default_factory=HoughOptions)
    # A model with fewer inliers than this is reported as no model; matches.
    min_inliers: int = 12
    # A model with fewer than `min_inliers` inliers but at least this many is kept as the
    # no-model result's `weak_inliers`: unverified candidates are ordered by them before
    # their bag-of-words score (0 never keeps them); matches.
    min_weak_inliers: int = 9
    # Before fitting (RANSAC, or the peaks of `hough`), skip a candidate whose fullest 4-D
    # Hough pose bin (`hough.pose_peak`) holds fewer than `min_inliers` matches: a true
    # match's inliers agree on one pose and gather there, a junk candidate's matches scatter
    # (docs/benchmarks.md gives the measurement).
    prefilter: bool = True
    # The matches the fullest pose bin needs for RANSAC to fit a candidate, with `prefilter`
    # (0: `min_inliers`, the least a verified candidate can have); matches.
    prefilter_votes: int = 0
    # Candidates matched at once, in bag-of-words order (`IndexView.verify`), while the
    # verification threads, if any, fit the ones before; the early stop's bar for a chunk
    # comes from the chunks before it. Every chunk pays one product call per cell, so a
    # chunk holds a usual shortlist, and a long one (the fallback's) is cut short by the
    # bar. The top `top_k` hits do not depend on it; candidates.
    chunk: int = 128

    def __post_init__(self) -> None:
        if self.chunk < 1 or self.prefilter_votes < 0:
            raise ValueError("chunk must be positive and prefilter_votes non-negative")


class VerifyMode(str, Enum):
    """Spatial verification of the shortlist."""

    NONE = "none"  # bag-of-words ranking only
    RANSAC = "ransac"  # OpenCV USAC MAGSAC homography
    HOUGH = "hough"  # Lowe's 4-D pose voting, then a least-squares affine and homography


class QueryKeypoints(Protocol):
    """The query side of a verification: `keypoints` `(N, 4) float32` rows `[x, y, size,
    angle_deg]` in query pixels, and `scale`, its detection pixels per query pixel
    (`viewfinder.indexer.features.Features` and the query pipeline's terms are such)."""

    @property
    def keypoints(self) -> np.ndarray: ...
    @property
    def scale(self) -> float: ...


@dataclass(frozen=True)
class QueryPoints:
    """Plain `QueryKeypoints`: `keypoints` `(N, 4) float32`, detected at `scale`."""

    keypoints: np.ndarray
    scale: float = 1.0


#: Inlier pairs a verified hit carries at most (`inlier_pairs`).
MAX_INLIER_PAIRS = 500


def inlier_pairs(
    query_keypoints: np.ndarray,
    db_keypoints: np.ndarray,
    matches: np.ndarray,
    inliers: np.ndarray,
    limit: int = MAX_INLIER_PAIRS,
) -> np.ndarray:
    """The inliers of a verification as point pairs: `(M, 4) float64` rows `[query_x,
    query_y, db_x, db_y]`, each in its own image's keypoint frame (the original pixels of
    the query, EXIF orientation applied, and of the database image), in the order of
    `matches`.

    `query_keypoints` `(N, 4)` and `db_keypoints` `(M', 4)` are the two images' keypoints,
    `matches` `(K, 2)` rows `(query_index, db_index)` and `inliers` `(K,) bool` the
    verification's mask over them. With more than `limit` inliers, `limit` of them are kept
    at an even stride over that order (the first and the last included): a deterministic
    subset that spreads over the image as the whole set does, since the order of tentative
    matches (by word, or by query keypoint) is unrelated to where they lie.
    """
    chosen = np.flatnonzero(np.asarray(inliers, bool))
    if chosen.size > limit:
        chosen = chosen[np.linspace(0, chosen.size - 1, limit).astype(np.int64)]
    pairs = np.asarray(matches).reshape(-1, 2)[chosen]
    return np.hstack(
        [
            np.asarray(query_keypoints, np.float64)[pairs[:, 0], :2],
            np.asarray(db_keypoints, np.float64)[pairs[:, 1], :2],
        ]
    )


def _detection_frame(query_scale: float) -> np.ndarray:
    """`(3, 3)` map from query pixels to the pixels its keypoints were detected in (pixel
    centres: detection = (query + 0.5) · scale − 0.5, as in :mod:`viewfinder.indexer.features`)."""
    offset = 0.5 * (query_scale - 1.0)
    return np.array([[query_scale, 0.0, offset], [0.0, query_scale, offset], [0.0, 0.0, 1.0]])


def verify_matches(
    mode: VerifyMode | str,
    query: QueryKeypoints,
    db_keypoints: np.ndarray,
    matches: np.ndarray,
    db_size: tuple[float, float],
    options: VerificationOptions = VerificationOptions(),
    peak: np.ndarray | None = None,
) -> Verification:
    """Verify one database image against the query from tentative matches `(K, 2)` rows
    `(query_index, db_index)` (formed by `viewfinder.service.search.matching.tentative_matches`
    from shared words or by `viewfinder.service.search.descriptor_matching.match_descriptors`).

    `mode` is `ransac` (`viewfinder.service.search.ransac.verify_ransac`) or `hough`
    (`viewfinder.service.search.hough.verify_hough`); a plain string is checked, and
    `none` or an unknown value is a `ValueError`. `db_keypoints` `(M, 4) float32` are
    `[x, y, size, angle_deg]` rows in database pixels, `db_size` its `(width, height)` px.
    The model is fitted with the query keypoints in detection pixels (`query.scale`), so
    that the verifiers' pixel tolerances mean the same whatever the upload's resolution,
    and the result is mapped back into query pixels. Returns a `Verification` whose
    `inliers` mask runs over `matches`, reported only with at least `options.min_inliers`
    inliers (otherwise `Verification.none`, with the inliers of a model too weak to accept
    as its `weak_inliers` when they are at least `options.min_weak_inliers`). `peak`, when
    given, is `hough.pose_peak` of these matches (as `hough.batched_pose_peaks` gives it for
    many images at once), which the RANSAC prefilter then does not compute again.
    """
    method = VerifyMode(mode)
    if method is VerifyMode.NONE:
        raise ValueError("verification mode 'none' verifies nothing")
    query_keypoints, query_scale = query.keypoints, float(query.scale)
    matches = np.asarray(matches).reshape(-1, 2)
    if len(matches) < options.min_inliers:  # cannot reach the acceptance bar
        return Verification.none(len(matches))
    seed = None
    if method is VerifyMode.RANSAC and options.prefilter:
        seed = (
            pose_peak(query_keypoints, db_keypoints, matches, db_size, options.hough)
            if peak is None
            else np.asarray(peak, np.int64)
        )
        if seed.size < max(options.prefilter_votes, options.min_inliers):
            return Verification.none(len(matches))
    to_detection = _detection_frame(query_scale)
    detected = np.array(query_keypoints, np.float32, copy=True)
    detected[:, :2] = detected[:, :2] * query_scale + to_detection[0, 2]
    detected[:, 2] *= query_scale
    if method is VerifyMode.RANSAC:
        result = verify_ransac(
            detected, db_keypoints, matches, db_size, options.ransac, fallback_seed=seed
        )
    else:
        result = verify_hough(
            detected,
            db_keypoints,
            matches,
            db_size,
            options.hough,
            min_peak_votes=options.min_inliers if options.prefilter else 0,
        )
    if result.num_inliers < options.min_inliers or result.query_from_db is None:
        weak = result.num_inliers if result.query_from_db is not None else 0
        kept = options.min_weak_inliers and weak >= options.min_weak_inliers
        return Verification.none(len(matches), weak if kept else 0)
    if query_scale == 1.0:
        return result
    query_from_db = np.linalg.solve(to_detection, result.query_from_db)
    return replace(result, query_from_db=query_from_db / query_from_db[2, 2])
