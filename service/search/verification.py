"""Spatial verification of a query against one database image: the entry point that
forms tentative matches and dispatches to RANSAC (:mod:`viewfinder.service.search.ransac`) or to Lowe's
generalized Hough transform (:mod:`viewfinder.service.search.hough`). Conventions (coordinates, keypoint
columns, `query_from_db`, inliers) are stated in :mod:`viewfinder.service.search.geometry`.

Re-ranking by the number of inliers follows Philbin et al., "Object retrieval with large
vocabularies and fast spatial matching", CVPR 2007.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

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
from viewfinder.service.search.matching import MatchingOptions, tentative_matches
from viewfinder.service.search.ransac import RansacOptions, verify_ransac

__all__ = [
    "PlausibilityOptions",
    "VERIFICATION_METHODS",
    "Verification",
    "VerificationOptions",
    "is_plausible",
    "project_outline",
    "project_points",
    "refine_homography",
    "reprojection_errors",
    "verify",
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
    # Before fitting (RANSAC, or the peaks of `hough`), skip a candidate whose fullest 4-D
    # Hough pose bin (`hough.pose_peak`) holds fewer than `min_inliers` matches. Among 100,000
    # distractors, junk candidates brought a median of 166 tentative matches and of 6 votes
    # in their fullest bin, while every verified candidate sampled had at least 0.92 times
    # its inliers there (see the README's figures).
    prefilter: bool = True


VERIFICATION_METHODS = ("ransac", "hough")


def verify(
    method: str,
    query_keypoints: np.ndarray,
    query_words: np.ndarray,
    db_keypoints: np.ndarray,
    db_words: np.ndarray,
    db_size: tuple[float, float],
    options: VerificationOptions = VerificationOptions(),
) -> Verification:
    """Verify one database image against the query.

    Forms tentative matches from shared visual words (:func:`tentative_matches`), fits a
    model with the chosen verifier and reports it only when it has at least
    ``options.min_inliers`` inliers.

    Args:
        method: ``'ransac'`` (:func:`viewfinder.service.search.ransac.verify_ransac`) or ``'hough'``
            (:func:`viewfinder.service.search.hough.verify_hough`).
        query_keypoints: ``(N, 4) float32`` ``[x, y, size, angle_deg]`` rows, query pixels.
        query_words: ``(N,)`` integer visual word of each query keypoint.
        db_keypoints: ``(M, 4) float32`` ``[x, y, size, angle_deg]`` rows, db pixels.
        db_words: ``(M,)`` integer visual word of each database keypoint.
        db_size: database image ``(width, height)``, pixels.
        options: matching, verifier and acceptance options.

    Returns:
        A :class:`Verification` whose ``inliers`` mask runs over the rows of
        ``tentative_matches(query_words, db_words, options.matching)`` (deterministic, so a
        caller can recompute them to draw the inlier pairs).

    Raises:
        ValueError: for an unknown ``method``.
    """
    return verify_matches(
        method,
        query_keypoints,
        db_keypoints,
        tentative_matches(query_words, db_words, options.matching),
        db_size,
        options,
    )


def _detection_frame(query_scale: float) -> np.ndarray:
    """`(3, 3)` map from query pixels to the pixels its keypoints were detected in (pixel
    centres: detection = (query + 0.5) · scale − 0.5, as in :mod:`viewfinder.indexer.features`)."""
    offset = 0.5 * (query_scale - 1.0)
    return np.array([[query_scale, 0.0, offset], [0.0, query_scale, offset], [0.0, 0.0, 1.0]])


def verify_matches(
    method: str,
    query_keypoints: np.ndarray,
    db_keypoints: np.ndarray,
    matches: np.ndarray,
    db_size: tuple[float, float],
    options: VerificationOptions = VerificationOptions(),
    query_scale: float = 1.0,
) -> Verification:
    """Verify given tentative matches ``(K, 2)`` ``(query_index, db_index)`` (formed by
    shared words or by :func:`viewfinder.service.search.descriptor_matching.match_descriptors`);
    otherwise as :func:`verify`, whose inlier mask then runs over ``matches``.

    ``query_scale`` is the query's detection pixels per query pixel
    (:attr:`viewfinder.indexer.features.Features.scale`): the model is fitted with the query
    keypoints in detection pixels, so that the verifiers' pixel tolerances mean the same
    whatever the upload's resolution, and the result is mapped back into query pixels.
    """
    if method not in VERIFICATION_METHODS:
        raise ValueError(
            f"unknown verification method {method!r}; expected one of {VERIFICATION_METHODS}"
        )
    matches = np.asarray(matches).reshape(-1, 2)
    if len(matches) < options.min_inliers:  # cannot reach the acceptance bar
        return Verification.none(len(matches))
    seed = None
    if method == "ransac" and options.prefilter:
        seed = pose_peak(query_keypoints, db_keypoints, matches, db_size, options.hough)
        if seed.size < options.min_inliers:
            return Verification.none(len(matches))
    to_detection = _detection_frame(query_scale)
    detected = np.array(query_keypoints, np.float32, copy=True)
    detected[:, :2] = detected[:, :2] * query_scale + to_detection[0, 2]
    detected[:, 2] *= query_scale
    if method == "ransac":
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
        return Verification.none(len(matches))
    if query_scale == 1.0:
        return result
    query_from_db = np.linalg.solve(to_detection, result.query_from_db)
    return replace(result, query_from_db=query_from_db / query_from_db[2, 2])
