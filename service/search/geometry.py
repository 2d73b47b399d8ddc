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

    points = np.array(
        [
            [0.0, 0.0, 1.0],
            [db_width, 0.0, 1.0],
            [db_width, db_height, 1.0],
            [0.0, db_height, 1.0],
            [0.5 * db_width, 0.5 * db_height, 1.0],
        ]
    )
    mapped = points @ h.T
    w = mapped[:, 2]
    if not (np.all(w > 0) or np.all(w < 0)):
        return False
    w_scale = np.abs(w).max()
    if np.abs(w).min() <= 1e-9 * w_scale:
        return False
    xy = mapped[:, :2] / w[:, None]

    # Edge cross products: all positive for the db rectangle in the y-down frame, so any
    # other sign pattern means a fold, a self-intersection or a mirror image.
    outline = xy[:4]
    edges = np.roll(outline, -1, axis=0) - outline
    turns = edges[:, 0] * np.roll(edges[:, 1], -1) - edges[:, 1] * np.roll(edges[:, 0], -1)
    if not np.all(turns > 0):
        return False

    area = 0.5 * float(
        np.dot(outline[:, 0], np.roll(outline[:, 1], -1))
        - np.dot(outline[:, 1], np.roll(outline[:, 0], -1))
    )
    area_ratio = area / (db_width * db_height)
    if not options.min_area_ratio <= area_ratio <= options.max_area_ratio:
        return False

    jacobians = (h[None, :2, :2] - xy[:, :, None] * h[None, 2:3, :2]) / w[:, None, None]
    singular = np.linalg.svd(jacobians, compute_uv=False)
    if not np.all(singular[:, 1] > 0):
        return False
    return bool(np.all(singular[:, 0] <= options.max_anisotropy * singular[:, 1]))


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
