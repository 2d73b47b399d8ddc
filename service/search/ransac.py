"""Spatial verification by robust model fitting over tentative matches (RANSAC family).

Fits a homography or an affine map from database pixels to query pixels with OpenCV's
implementation of the USAC framework (Raguram, Chum, Pollefeys, Matas & Frahm, "USAC: A
universal framework for random sample consensus", TPAMI 2013); the default estimator is
MAGSAC++ (Barath, Noskova, Ivashechkin & Matas, CVPR 2020), which scores models by
marginalising over the noise scale instead of counting points under one threshold.
A 4-point sample needs an inlier ratio of about 1/6 or more to be drawn clean within
`max_iters = 10000` at `confidence = 0.999`; below that, Hough voting
(`viewfinder.service.search.hough`) still finds the model. The fitted model is checked with
`viewfinder.service.search.geometry.is_plausible` and, optionally, polished with
`viewfinder.service.search.geometry.refine_homography`. Philbin et al. (CVPR 2007) use the
same verify-then-count scheme to re-rank retrieval results.

Keypoint and transform conventions are those of `viewfinder.service.search.geometry`.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np

from viewfinder.service.search.geometry import (
    Verification,
    is_plausible,
    refine_homography,
    reprojection_errors,
)

RANSAC_MODELS = ("homography", "affine")
#: Point pairs in a minimal sample of each model.
MIN_SAMPLE = {"homography": 4, "affine": 3}


@dataclass(frozen=True)
class RansacOptions:
    """Options of `verify_ransac`."""

    # Model fitted by the robust estimator: "homography" (8 dof) or "affine" (6 dof).
    model: str = "homography"
    # OpenCV robust-estimation flag (cv2.USAC_MAGSAC, cv2.USAC_ACCURATE, cv2.RANSAC, ...).
    method: int = cv2.USAC_MAGSAC
    # Inlier reprojection error; query detection pixels (see `verify_matches`: the same
    # tolerance whatever the upload's resolution). For USAC_MAGSAC OpenCV treats it as the
    # largest noise scale considered and returns the points under it as inliers.
    threshold_px: float = 6.0
    # Probability that the estimator draws at least one all-inlier sample; 1.
    confidence: float = 0.999
    # Most robust-estimation iterations; iterations.
    max_iters: int = 10000
    # A candidate whose fullest Hough pose bin (the `fallback_seed` of `verify_ransac`)
    # holds fewer matches than `small_bin` is sampled with at most `small_bin_iters`
    # iterations instead. Such a bin is mostly chance: a wrong image's few agreeing matches
    # among hundreds, where the sampling never reaches its confidence and runs to its
    # limit. A true model missed by the shorter search is mostly still found by the fit on
    # the bin (`affine_fallback`), whose matches are nearly all inliers; a plane under strong
    # perspective spreads its matches over several bins, hence a low threshold. 0 turns it
    # off.
    small_bin: int = 20
    small_bin_iters: int = 1000
    # A candidate whose fullest pose bin holds fewer than `gate_bin` matches is fitted on
    # every match only when a short fit to the bin's matches alone (a homography or an
    # affine map, each sampled at most `gate_iters` times, then polished on every match as
    # below) keeps at least `gate_inliers` of them. A wrong image's bin is chance agreement,
    # whose polished models keep little more than the 4 matches a homography always fits; a
    # true one's bin is mostly inliers, and one of its two models keeps them and the inliers
    # around them (a plane under perspective needs the homography, a bin too flat for it
    # the affine map; docs/benchmarks.md gives the measurement). 0 turns it off.
    gate_bin: int = 60
    gate_iters: int = 100
    gate_inliers: int = 6
    # Polish the model with a least-squares homography on its inliers (the result is then
    # projective even when model is "affine").
    refine: bool = True
    # Most least-squares rounds of the polishing step; rounds.
    refine_iterations: int = 5
    # When the homography fit gives no model or an implausible one, fit again (then polish
    # as above on every match) on the matches of the fullest Hough pose bin when the caller
    # has them (`verify_matches` with its prefilter), or an affine map on every match when
    # it has not: few true matches among many false ones let the 8-dof sample fold into an
    # implausible model, or settle on a plausible one that keeps only a few of them, and the
    # pose bin holds them nearly without the false ones, so the fit is quick. On the bin,
    # both a homography (a plane under strong perspective, whose far matches an affine map
    # leaves beyond the threshold) and an affine map (a bin too small or too flat for 8
    # dof) are fitted. With a bin, this also happens when the homography keeps fewer inliers
    # than the bin holds matches; of all the models, the one with most inliers is kept.
    affine_fallback: bool = True

    def __post_init__(self) -> None:
        if self.model not in RANSAC_MODELS:
            raise ValueError(f"unknown model {self.model!r}; expected one of {RANSAC_MODELS}")
        if self.small_bin < 0 or self.small_bin_iters < 1:
            raise ValueError("small_bin must be non-negative and small_bin_iters positive")
        if min(self.gate_bin, self.gate_inliers) < 0 or self.gate_iters < 1:
            raise ValueError("gate_bin and gate_inliers must be non-negative, gate_iters positive")


def verify_ransac(
    query_keypoints: np.ndarray,
    db_keypoints: np.ndarray,
    matches: np.ndarray,
    db_size: tuple[float, float],
    options: RansacOptions = RansacOptions(),
    fallback_seed: np.ndarray | None = None,
) -> Verification:
    """Fit a transform from the database image to the query by robust sampling.

    `query_keypoints` `(N, 4) float32` and `db_keypoints` `(M, 4) float32` are
    `[x, y, size, angle_deg]` rows (only x and y are used); `matches` `(K, 2)` integer holds
    the tentative `(query_index, db_index)` pairs; `db_size` is the database image's
    `(width, height)` in pixels; `options` are the estimator settings. `fallback_seed` `(P,)`
    indexes the `matches` that the affine fallback (`RansacOptions.affine_fallback`) fits,
    e.g. the fullest Hough pose bin's; every match when None. Fewer than
    `options.small_bin` of them cap every fit's iterations at `options.small_bin_iters`;
    fewer than `options.gate_bin` make the fits on every match wait for the bin's short fit
    (`RansacOptions.gate_inliers`), without which the result is no model.

    Returns a `Verification` over the `K` matches: no model (zero inliers) when there are
    too few matches for a minimal sample (4 for a homography, 3 for an affine map), when the
    estimator fails, or when the model is not plausible (a homography's failure, or one
    that keeps fewer inliers than the pose bin holds matches, is fitted again on the pose
    bin, see `RansacOptions.affine_fallback`).
    """
    matches = np.asarray(matches).reshape(-1, 2)
    num_matches = len(matches)
    if num_matches < MIN_SAMPLE[options.model]:
        return Verification.none(num_matches)

    # Rows gathered by `np.take` (whole rows, unlike indexing), then widened.
    query_xy = np.take(query_keypoints, matches[:, 0], axis=0)[:, :2].astype(np.float64)
    db_xy = np.take(db_keypoints, matches[:, 1], axis=0)[:, :2].astype(np.float64)
    seed = None if fallback_seed is None else np.asarray(fallback_seed, np.int64)
    if seed is not None and not _passes_gate(db_xy, query_xy, seed, db_size, options):
        return Verification.none(num_matches)
    if seed is not None and seed.size < options.small_bin:
        options = replace(options, max_iters=min(options.max_iters, options.small_bin_iters))
    result = _fitted(options.model, db_xy, query_xy, np.arange(num_matches), db_size, options)
    if options.model == "homography" and options.affine_fallback:
        sample = np.arange(num_matches) if seed is None else seed
        # The homography failed, or kept fewer inliers than the pose bin holds matches.
        weak = result is None or (seed is not None and result.num_inliers < sample.size)
        refits = ("homography", "affine") if seed is not None else ("affine",)
        for refit in _fits(refits if weak else (), db_xy, query_xy, sample, db_size, options):
            if refit is not None and (result is None or refit.num_inliers > result.num_inliers):
                result = refit
    return Verification.none(num_matches) if result is None else result


def _passes_gate(
    db_xy: np.ndarray,
    query_xy: np.ndarray,
    seed: np.ndarray,
    db_size: tuple[float, float],
    options: RansacOptions,
) -> bool:
    """Whether the `(K, 2)` point pairs go on to the fits on every match: their pose bin,
    the pairs `seed` `(P,)`, holds at least `options.gate_bin` of them, or its short fits
    (`RansacOptions.gate_inliers`) keep at least `options.gate_inliers` pairs."""
    if seed.size >= options.gate_bin or not options.gate_inliers:
        return True
    short = replace(options, max_iters=min(options.max_iters, options.gate_iters))
    fits = _fits(("homography", "affine"), db_xy, query_xy, seed, db_size, short)
    return any(fit is not None and fit.num_inliers >= options.gate_inliers for fit in fits)


def _fits(
    models: Sequence[str],
    db_xy: np.ndarray,
    query_xy: np.ndarray,
    sample: np.ndarray,
    db_size: tuple[float, float],
    options: RansacOptions,
) -> Iterator[Verification | None]:
    """`_fitted` of each of `models` (in turn, as they are asked for) on the pairs
    `sample`, of those whose minimal sample `sample` holds."""
    for model in models:
        if sample.size >= MIN_SAMPLE[model]:
            yield _fitted(model, db_xy, query_xy, sample, db_size, options)


def _fitted(
    model: str,
    db_xy: np.ndarray,
    query_xy: np.ndarray,
    sample: np.ndarray,
    db_size: tuple[float, float],
    options: RansacOptions,
) -> Verification | None:
    """The `Verification` over all `(K, 2)` point pairs of the model robustly fitted to the
    pairs `sample` `(S,)` and then polished on all of them (`RansacOptions.refine`), or None
    when no plausible model is found."""
    query_from_db = _robust_fit(model, db_xy[sample], query_xy[sample], db_size, options)
    if query_from_db is None:
        return None
    if options.refine:
        query_from_db, inliers = refine_homography(
            query_xy, db_xy, query_from_db, options.threshold_px, db_size, options.refine_iterations
        )
    else:
        inliers = reprojection_errors(query_from_db, query_xy, db_xy) < options.threshold_px
    return Verification(
        num_inliers=int(inliers.sum()), query_from_db=query_from_db, inliers=inliers
    )


def _robust_fit(
    model: str,
    db_xy: np.ndarray,
    query_xy: np.ndarray,
    db_size: tuple[float, float],
    options: RansacOptions,
) -> np.ndarray | None:
    """The plausible `(3, 3)` query_from_db that OpenCV's robust estimator fits to the
    `(K, 2)` point pairs with a `model` ("homography" or "affine"), or None."""
    try:
        if model == "homography":
            fitted, _ = cv2.findHomography(
                db_xy,
                query_xy,
                options.method,
                options.threshold_px,
                maxIters=options.max_iters,
                confidence=options.confidence,
            )
        else:
            affine, _ = cv2.estimateAffine2D(
                db_xy,
                query_xy,
                method=options.method,
                ransacReprojThreshold=options.threshold_px,
                maxIters=options.max_iters,
                confidence=options.confidence,
            )
            fitted = None if affine is None else np.vstack([affine, [0.0, 0.0, 1.0]])
    except cv2.error:
        # Degenerate input (for example all points coincident) is an expected failure.
        return None
    if fitted is None or not np.all(np.isfinite(fitted)) or abs(fitted[2, 2]) < 1e-12:
        return None
    query_from_db = np.asarray(fitted, dtype=np.float64) / fitted[2, 2]
    return query_from_db if is_plausible(query_from_db, db_size[0], db_size[1]) else None
