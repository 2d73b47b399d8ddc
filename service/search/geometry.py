"""Geometry shared by the verifiers: the verification result, projections, plausibility of
a transform and the final least-squares homography refinement.

Conventions, stated once for the verifiers:

- Coordinates are `(x, y)` pixels as in OpenCV: x to the right, y down, origin at the
  top-left corner of the image.
- Keypoints are `(N, 4) float32` rows `[x, y, size, angle]` in their own image's pixel
  coordinates: `size` is OpenCV's `KeyPoint.size` (SIFT region diameter, px) and
  `angle` is OpenCV's `KeyPoint.angle` (degrees in `[0, 360)`, measured in the same
  y-down frame, so that rotating an image by the matrix `[[c, -s], [s, c]]` of angle `φ`
  adds `φ` to every keypoint angle).
- `query_from_db` is a `(3, 3) float64` homography mapping homogeneous database pixels
  `(x, y, 1)` to query pixels, normalised so that `query_from_db[2, 2] == 1`.
- An inlier is a tentative match whose database keypoint, mapped by `query_from_db`, lands
  within the verifier's `threshold_px` (Euclidean distance, query pixels) of its query
  keypoint. Both verifiers count inliers this way, so their counts are comparable.

Re-ranking by the number of inliers follows Philbin et al., "Object retrieval with large
vocabularies and fast spatial matching", CVPR 2007.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class Verification:
    """Outcome of verifying one database image against the query.

    `num_inliers == 0` and `query_from_db is None` when no acceptable model was found;
    that is a normal outcome, not an error.
    """

    # Number of tentative matches consistent with the model; matches.
    num_inliers: int
    # (3, 3) float64 homography from database pixels to query pixels, or None.
    query_from_db: np.ndarray | None
    # (K,) bool over the K tentative matches that were verified; True for an inlier.
    inliers: np.ndarray
    # (M, 4) float64 rows [query_x, query_y, db_x, db_y] of inliers, original px of each
    # image (`verification.inlier_pairs`); None unless asked for (and for no model).
    inlier_pairs: np.ndarray | None = None
    # With no acceptable model: the inliers of the best model found all the same, too few
    # to verify (`VerificationOptions.min_weak_inliers`), 0 when there is none; they order
    # the unverified candidates (`hits.order_candidates`).
    weak_inliers: int = 0

    @classmethod
    def none(cls, num_matches: int, weak_inliers: int = 0) -> Verification:
        """The "no model" result for `num_matches` tentative matches; `weak_inliers`, the
        inliers of a model too weak to accept."""
        return cls(
            num_inliers=0,
            query_from_db=None,
            inliers=np.zeros(num_matches, dtype=bool),
            weak_inliers=weak_inliers,
        )

    @property
    def found(self) -> bool:
        """Whether a model was found."""
        return self.query_from_db is not None


@dataclass(frozen=True)
class PlausibilityOptions:
    """Options of `is_plausible`; the bounds are loose on purpose: they reject only
    transforms no photograph of a planar or distant scene produces."""

    # Smallest area of the projected db outline relative to the db image area; ratio.
    min_area_ratio: float = 1e-4
    # Largest area of the projected db outline relative to the db image area; ratio.
    max_area_ratio: float = 1e4
    # Largest ratio of the local Jacobian's singular values at the db corners and centre
    # (1 for a similarity; the strong viewpoint changes of Oxford 'graf', img1→img6 and its
    # inverse, stay below the bound); ratio.
    max_anisotropy: float = 30.0


def _normalised(query_from_db: np.ndarray) -> np.ndarray:
    """Scale a homography so that its `[2, 2]` entry is 1 (when that entry is usable)."""
    h = np.asarray(query_from_db, dtype=np.float64)
    scale = h[2, 2]
    if np.isfinite(scale) and abs(scale) > 1e-12:
        return h / scale
    return h.copy()


def project_points(query_from_db: np.ndarray, db_xy: np.ndarray) -> np.ndarray:
    """Map database points into the query with a homography (perspective divide included).

    `query_from_db` `(3, 3)` homography, `db_xy` `(K, 2)` database points in `(x, y)` pixels
    → `(K, 2) float64` query points; `inf`/`nan` where a point maps to infinity.
    """
    h = np.asarray(query_from_db, dtype=np.float64)
    xy = np.asarray(db_xy, dtype=np.float64).reshape(-1, 2)
    mapped = xy @ h[:, :2].T + h[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return mapped[:, :2] / mapped[:, 2:3]


def reprojection_errors(
    query_from_db: np.ndarray, query_xy: np.ndarray, db_xy: np.ndarray
) -> np.ndarray:
    """Distance between each query point and its database point mapped into the query.

    `query_from_db` `(3, 3)` homography, `query_xy` `(K, 2)` query points and `db_xy`
    `(K, 2)` database points, both in pixels → `(K,) float64` Euclidean errors in query
    pixels; `inf` where undefined.
    """
    diff = project_points(query_from_db, db_xy) - np.asarray(query_xy, dtype=np.float64)
    errors = np.hypot(diff[:, 0], diff[:, 1])
    errors[~np.isfinite(errors)] = np.inf
    return errors


def project_outline(query_from_db: np.ndarray, width: float, height: float) -> np.ndarray:
    """The database image's outline in the query.

    `query_from_db` `(3, 3)` homography, `width` and `height` the database image's size in
    pixels → `(4, 2) float64`: the corners `(0, 0), (w, 0), (w, h), (0, h)` mapped into the
    query, in that order.
    """
    corners = np.array([[0.0, 0.0], [width, 0.0], [width, height], [0.0, height]])
    return project_points(query_from_db, corners)


def is_plausible(
    query_from_db: np.ndarray | None,
    db_width: float,
    db_height: float,
    options: PlausibilityOptions = PlausibilityOptions(),
) -> bool:
    """Whether a homography could come from a real view of the database image.

    Rejected: non-finite entries; the db image crossing the line at infinity (the
    homogeneous scale changes sign over its corners); a projected outline that is not a
    convex quadrilateral with the original orientation (self-intersecting, folded or
    mirrored); an outline area outside `[min_area_ratio, max_area_ratio] × w × h`; and
    near-singular maps whose local Jacobian `J(p) = (H₂ₓ₂ − p' h₃ᵀ) / w(p)` at the corners
    or centre has singular values further apart than `max_anisotropy`.

    `query_from_db` is a `(3, 3)` homography, or None (never plausible); `db_width` and
    `db_height` are the database image's size in pixels; `options` holds the bounds. True
    when the transform passes every check.
    """
    if query_from_db is None:
        return False
    h = np.asarray(query_from_db, dtype=np.float64)
    if h.shape != (3, 3) or not np.all(np.isfinite(h)) or db_width <= 0 or db_height <= 0:
        return False
    # Scalar arithmetic: on five points, numpy's calls would cost far more than the work.
    (h00, h01, h02), (h10, h11, h12), (h20, h21, h22) = h.tolist()
    width, height = float(db_width), float(db_height)
    points = ((0.0, 0.0), (width, 0.0), (width, height), (0.0, height))
    points += ((0.5 * width, 0.5 * height),)
    mapped = [
        (h00 * x + h01 * y + h02, h10 * x + h11 * y + h12, h20 * x + h21 * y + h22)
        for x, y in points
    ]
    w = [m[2] for m in mapped]
    if not (all(v > 0 for v in w) or all(v < 0 for v in w)):
        return False
    if min(abs(v) for v in w) <= 1e-9 * max(abs(v) for v in w):
        return False
    xy = [(mx / mw, my / mw) for mx, my, mw in mapped]

    # Edge cross products: all positive for the db rectangle in the y-down frame, so any
    # other sign pattern means a fold, a self-intersection or a mirror image.
    outline = xy[:4]
    edges = [
        (outline[(i + 1) % 4][0] - x, outline[(i + 1) % 4][1] - y)
        for i, (x, y) in enumerate(outline)
    ]
    for i, (ex, ey) in enumerate(edges):
        nx, ny = edges[(i + 1) % 4]
        if not ex * ny - ey * nx > 0:
            return False
    area = 0.5 * sum(
        x * outline[(i + 1) % 4][1] - y * outline[(i + 1) % 4][0]
        for i, (x, y) in enumerate(outline)
    )
    if not options.min_area_ratio <= area / (width * height) <= options.max_area_ratio:
        return False

    for (u, v), scale in zip(xy, w, strict=True):
        # J = (H₂ₓ₂ − p' h₃ᵀ) / w, and its singular values in closed form: with
        # e, f, g, k the halves of J's sums and differences, σ = |(e, k)| ± |(f, g)|.
        j00, j01 = (h00 - u * h20) / scale, (h01 - u * h21) / scale
        j10, j11 = (h10 - v * h20) / scale, (h11 - v * h21) / scale
        q = math.hypot(0.5 * (j00 + j11), 0.5 * (j10 - j01))
        r = math.hypot(0.5 * (j00 - j11), 0.5 * (j10 + j01))
        largest, smallest = q + r, abs(q - r)
        if not (smallest > 0 and largest <= options.max_anisotropy * smallest):
            return False
    return True


def refine_homography(
    query_xy: np.ndarray,
    db_xy: np.ndarray,
    query_from_db: np.ndarray,
    threshold_px: float,
    db_size: tuple[float, float],
    num_iterations: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Polish a model with a least-squares homography on its inliers.

    Each round fits a homography to the current inliers (`cv2.findHomography` with
    method 0: normalised DLT then Levenberg–Marquardt on the reprojection error, Hartley &
    Zisserman, *Multiple View Geometry*, 2nd ed., Alg. 4.2 and §4.2.2) and recounts the
    inliers over all matches; rounds stop when the inlier set no longer changes. The
    result of a round replaces the current model only when it keeps at least as many
    inliers and passes `is_plausible`, so refinement never makes a model worse.

    `query_xy` and `db_xy` `(K, 2)` are the query and database points of the tentative
    matches, in pixels; `query_from_db` `(3, 3)` is the model to refine (a homography or an
    affine map); `threshold_px` is the inlier reprojection error in query pixels; `db_size`
    is the database image's `(width, height)` in pixels; `num_iterations` bounds the
    refitting rounds. Returns `(query_from_db, inliers)`: the `(3, 3) float64` refined (or
    unchanged) model and its `(K,) bool` inlier mask.
    """
    q = np.asarray(query_xy, dtype=np.float64).reshape(-1, 2)
    d = np.asarray(db_xy, dtype=np.float64).reshape(-1, 2)
    best = _normalised(query_from_db)
    best_inliers = reprojection_errors(best, q, d) < threshold_px
    inliers = best_inliers
    for _ in range(num_iterations):
        if int(inliers.sum()) < 4:
            break
        try:
            fitted, _ = cv2.findHomography(d[inliers], q[inliers], 0)
        except cv2.error:
            break
        if fitted is None:
            break
        fitted = _normalised(fitted)
        new_inliers = reprojection_errors(fitted, q, d) < threshold_px
        if int(new_inliers.sum()) < int(best_inliers.sum()) or not is_plausible(
            fitted, db_size[0], db_size[1]
        ):
            break
        best, best_inliers = fitted, new_inliers
        if np.array_equal(new_inliers, inliers):
            break
        inliers = new_inliers
    return best, best_inliers
