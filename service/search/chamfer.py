"""Chamfer verification: whether the edges of a database image, placed in the query by a
pose, land on edges of the query. A second witness for a pose, which does not depend on
keypoints: what confirms a match when a logo, a sign or a silhouette has too few of them.

The query's edges are found once (Canny) and turned into their distance transform, so that
the distance from any point to the nearest query edge is one lookup (Barrow, Tenenbaum,
Bolles & Wolf, "Parametric correspondence and chamfer matching", IJCAI 1977; Borgefors,
"Hierarchical chamfer matching", PAMI 1988). The transform also carries, per pixel, the
orientation of that nearest edge, so a model point counts only where its own edge
orientation, carried through the pose, agrees: oriented chamfer matching (Shotton, Blake &
Cipolla, "Multiscale categorical object recognition using contour fragments", PAMI 2008).
A pose's score is the bounded-error form: the share of model points within `tolerance_px`
of a query edge of the same orientation, points mapped outside the query counting as
misses; its complement is the partial directed Hausdorff fraction of Huttenlocher,
Klanderman & Rucklidge ("Comparing images using the Hausdorff distance", PAMI 1993).

Clutter makes any pose score a little: a query full of edges has some within 2 px of almost
anywhere. So a score is judged against the same model under perturbed poses (`edge_test`):
the pose is edge-verified when its score is far above what shifted, rotated and rescaled
versions of it get in the same part of the query.

Conventions are those of `viewfinder.service.search.geometry`: `(x, y)` pixels, and a pose
is `query_from_db`, a `(3, 3)` homography from database pixels to query pixels. Angles of
edges are gradient directions in radians modulo π (an edge's contrast may reverse when the
background behind an object changes). Pure: arrays in, numbers out.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import minimize

from viewfinder.service.search.geometry import project_points


@dataclass(frozen=True)
class ChamferOptions:
    """Edges, the score of a pose and the test that accepts it."""

    # Longer side of the query image whose edges are compared, px (the query is shrunk to it).
    query_side: int = 512
    # Gaussian blur before Canny, px of the image edges are found in (query at `query_side`).
    query_blur: float = 1.0
    # The same for a database image's edge model (a 160 px thumbnail is smooth already).
    model_blur: float = 0.7
    # Canny's hysteresis thresholds on the L2 Sobel gradient; grey levels per px.
    canny_low: float = 30.0
    canny_high: float = 75.0
    # Edge points a database model keeps at most (an even stride over them); points.
    max_model_points: int = 400
    # A model point is on a query edge within this distance; px at `query_side`.
    tolerance_px: float = 2.0
    # ... and when the two edges' orientations differ by at most this; degrees.
    max_angle_deg: float = 20.0
    # The cost of `chamfer_cost` is truncated at this distance; px at `query_side`.
    truncation_px: float = 8.0
    # Perturbed poses the baseline of `edge_test` is measured on; poses.
    num_perturbed: int = 24
    # Their shifts, as a share of the model's extent (its edge points' bounding box).
    min_shift: float = 0.08
    max_shift: float = 0.3
    # Their rotations, at most this either way, about the model's centre; degrees.
    max_rotation_deg: float = 25.0
    # Their scale changes, at most this factor either way; ratio.
    max_scale: float = 1.25
    # Seed of the perturbations (the same for every candidate: results are deterministic).
    seed: int = 0
    # The test (`edge_test`): the lowest score a verified pose has; share of model points.
    min_score: float = 0.4
    # ... and how far above the perturbed poses' mean it must be; share of model points.
    min_margin: float = 0.25
    # ... in standard deviations of their scores; 1.
    min_z: float = 4.0
    # Model points the test needs (fewer: the edges cannot decide); points.
    min_model_points: int = 30

    def __post_init__(self) -> None:
        if self.query_side < 32 or self.max_model_points < 1 or self.num_perturbed < 2:
            raise ValueError("query_side ≥ 32, max_model_points ≥ 1 and num_perturbed ≥ 2")
        if not 0 < self.tolerance_px < self.truncation_px:
            raise ValueError("0 < tolerance_px < truncation_px")


@dataclass(frozen=True)
class EdgeModel:
    """The edges of a database image: `points` `(P, 2) float64` in its pixels and their
    gradient directions `angles` `(P,) float64`, radians in `[0, π)`."""

    points: np.ndarray
    angles: np.ndarray

    @property
    def size(self) -> int:
        return int(self.points.shape[0])


@dataclass(frozen=True)
class QueryEdges:
    """The query's edges at the comparison scale: `distance` `(h, w) float32`, each pixel's
    distance to the nearest edge pixel (px of this image), and `angle` `(h, w) uint8`, that
    edge's gradient direction in units of π/180 (0–179). `scale` is these pixels per query
    pixel; `frame` `(x0, y0, x1, y1)` is the part of the query searched, query px."""

    distance: np.ndarray
    angle: np.ndarray
    scale: float
    frame: tuple[float, float, float, float]


def _edges(
    grey: np.ndarray, blur: float, options: ChamferOptions
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Canny edges of a grey image after a Gaussian blur of σ `blur` px: their rows and
    columns `(E,) int64` in raster order and their gradient directions `(E,) float64`
    (radians in `[0, π)`)."""
    image = np.asarray(grey, np.uint8)
    if blur > 0:
        image = cv2.GaussianBlur(image, (0, 0), blur)
    gx = cv2.Sobel(image, cv2.CV_16S, 1, 0, ksize=3)
    gy = cv2.Sobel(image, cv2.CV_16S, 0, 1, ksize=3)
    edges = cv2.Canny(gx, gy, options.canny_low, options.canny_high, L2gradient=True)
    rows, cols = np.nonzero(edges)
    angles = np.mod(np.arctan2(gy[rows, cols].astype(np.float64), gx[rows, cols]), np.pi)
    return rows, cols, angles


def edge_model(
    grey: np.ndarray, scale: float = 1.0, options: ChamferOptions = ChamferOptions()
) -> EdgeModel:
    """The edge model of an image from its grey picture `grey` `(h, w) uint8`, drawn at
    `scale` of its pixels (a thumbnail: thumbnail px per image px): Canny edge points, at
    most `options.max_model_points` of them at an even stride in raster order, in the
    image's own pixels (pixel centres: image = (picture + 0.5) / scale − 0.5)."""
    ys, xs, angles = _edges(grey, options.model_blur, options)
    if xs.size > options.max_model_points:
        keep = np.linspace(0, xs.size - 1, options.max_model_points).astype(np.int64)
        ys, xs, angles = ys[keep], xs[keep], angles[keep]
    points = (np.stack([xs, ys], axis=1).astype(np.float64) + 0.5) / scale - 0.5
    return EdgeModel(points, angles)


def query_edges(
    grey: np.ndarray,
    scale: float,
    frame: tuple[float, float, float, float] | None = None,
    options: ChamferOptions = ChamferOptions(),
) -> QueryEdges:
    """The distance transform of the query's edges (`cv2.distanceTransformWithLabels`,
    5×5 mask) with the orientation of each pixel's nearest edge. `grey` `(h, w) uint8` is the
    query drawn at `scale` of its pixels; it is shrunk to `options.query_side` on its longer
    side first (never enlarged). `frame` is the part of the query searched (query px; all
    of it when None): model points mapped outside it are misses."""
    grey = np.asarray(grey, np.uint8)
    height, width = grey.shape
    factor = min(1.0, options.query_side / max(height, width))
    if factor < 1.0:
        size = (max(1, round(width * factor)), max(1, round(height * factor)))
        grey = cv2.resize(grey, size, interpolation=cv2.INTER_AREA)
        factor = grey.shape[1] / width
    rows, cols, angles = _edges(grey, options.query_blur, options)
    if frame is None:
        frame = (0.0, 0.0, width / scale, height / scale)
    if not rows.size:
        distance = np.full(grey.shape, np.float32(1e4))
        return QueryEdges(distance, np.zeros(grey.shape, np.uint8), scale * factor, frame)
    background = np.ones(grey.shape, np.uint8)
    background[rows, cols] = 0
    distance, labels = cv2.distanceTransformWithLabels(
        background, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
    )
    # With DIST_LABEL_PIXEL, edge pixels are labelled 1, 2, … in raster order, the order
    # of `np.nonzero`.
    degrees = (np.rint(angles * (180.0 / np.pi)).astype(np.int64) % 180).astype(np.uint8)
    return QueryEdges(distance, degrees[labels - 1], scale * factor, frame)


@dataclass(frozen=True)
class _Placed:
    """Model points placed in the query's edge image by `n` poses: `inside` `(n, P) bool`
    where a point lands inside the frame, the nearest pixel `row`, `col` `(n, P) intp` of
    each (clipped into the image), its position `xy` `(n, P, 2)` (edge-image px) and the
    gradient direction of its mapped edge `angle` `(n, P)` (radians mod π)."""

    inside: np.ndarray
    row: np.ndarray
    col: np.ndarray
    xy: np.ndarray
    angle: np.ndarray


def _place(model: EdgeModel, edges: QueryEdges, poses: np.ndarray) -> _Placed:
    """Place the model by each of `poses` `(n, 3, 3)`."""
    h = np.asarray(poses, np.float64).reshape(-1, 3, 3)
    n = model.size
    # Each point and a point one pixel along its edge (the tangent (−sin θ, cos θ)): the
    # mapped tangent is their difference, and the mapped gradient is perpendicular to it.
    ahead = model.points + np.stack([-np.sin(model.angles), np.cos(model.angles)], axis=1)
    points = np.hstack([np.vstack([model.points, ahead]), np.ones((2 * n, 1))])
    mapped = points[None] @ h.transpose(0, 2, 1)  # (poses, 2P, 3)
    w = mapped[:, :, 2]
    positive = (w[:, :n] > 1e-12) & (w[:, n:] > 1e-12)
    query_xy = (
        mapped[:, :, :2] / np.where(np.concatenate([positive, positive], 1), w, 1.0)[:, :, None]
    )
    tangent = query_xy[:, n:] - query_xy[:, :n]
    angle = np.mod(np.arctan2(-tangent[:, :, 0], tangent[:, :, 1]), np.pi)
    xy = (query_xy[:, :n] + 0.5) * edges.scale - 0.5
    x0, y0, x1, y1 = edges.frame
    rows, cols = edges.distance.shape
    col, row = np.rint(xy[:, :, 0]), np.rint(xy[:, :, 1])
    qx, qy = query_xy[:, :n, 0], query_xy[:, :n, 1]
    inside = (
        positive
        & (qx >= x0)
        & (qx < x1)
        & (qy >= y0)
        & (qy < y1)
        & (col >= 0)
        & (col < cols)
        & (row >= 0)
        & (row < rows)
    )
    row = np.where(inside, row, 0).astype(np.intp)
    col = np.where(inside, col, 0).astype(np.intp)
    return _Placed(inside, row, col, xy, angle)


def _angle_errors(edges: QueryEdges, placed: _Placed) -> np.ndarray:
    """`(n, P)` orientation differences (radians, in `[0, π/2]`) between the placed points
    and the nearest query edge of their pixel."""
    diff = np.abs(placed.angle - edges.angle[placed.row, placed.col] * (np.pi / 180.0))
    return np.minimum(diff, np.pi - diff)


def edge_scores(
    model: EdgeModel,
    edges: QueryEdges,
    poses: np.ndarray,
    options: ChamferOptions = ChamferOptions(),
) -> np.ndarray:
    """The bounded-error oriented score of each pose `(n, 3, 3)` (`query_from_db`): the
    share of the model's points it maps inside the frame within `options.tolerance_px` of
    a query edge (at their nearest pixel) whose orientation differs from theirs (carried
    through the pose) by at most `options.max_angle_deg`. `(n,) float64` in `[0, 1]`; 0
    for an empty model."""
    poses = np.asarray(poses, np.float64).reshape(-1, 3, 3)
    if not model.size:
        return np.zeros(len(poses))
    placed = _place(model, edges, poses)
    near = edges.distance[placed.row, placed.col] <= options.tolerance_px
    aligned = _angle_errors(edges, placed) <= np.radians(options.max_angle_deg)
    return np.count_nonzero(near & aligned & placed.inside, axis=1) / model.size


def edge_score(
    model: EdgeModel,
    edges: QueryEdges,
    query_from_db: np.ndarray,
    options: ChamferOptions = ChamferOptions(),
) -> float:
    """`edge_scores` of one pose `(3, 3)`."""
    return float(edge_scores(model, edges, query_from_db, options)[0])


def chamfer_cost(
    model: EdgeModel,
    edges: QueryEdges,
    query_from_db: np.ndarray,
    options: ChamferOptions = ChamferOptions(),
) -> float:
    """The truncated oriented chamfer cost of a pose `(3, 3)`, in `[0, 1]`: the mean over
    the model's points of `min(d + λ·Δθ, τ) / τ`, `d` the distance to the nearest query edge
    (bilinear, px at the comparison scale), `Δθ` the orientation difference with it
    (radians), `λ = tolerance_px / max_angle` and `τ = truncation_px`; a point outside the
    frame costs 1 (the oriented chamfer distance of Shotton et al. 2008, §3, truncated).
    1 for an empty model."""
    if not model.size:
        return 1.0
    placed = _place(model, edges, query_from_db)
    xy = placed.xy[0].astype(np.float32)
    distance = cv2.remap(
        edges.distance, xy[:, :1], xy[:, 1:], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    ).ravel()
    weight = options.tolerance_px / np.radians(options.max_angle_deg)
    cost = np.minimum(distance + weight * _angle_errors(edges, placed)[0], options.truncation_px)
    cost = np.where(placed.inside[0], cost, options.truncation_px)
    return float(cost.mean() / options.truncation_px)


def _extent(model: EdgeModel) -> tuple[np.ndarray, float]:
    """The centre `(2,)` of the model's bounding box and its larger side (≥ 1), db px."""
    low, high = model.points.min(axis=0), model.points.max(axis=0)
    return (low + high) / 2, max(float((high - low).max()), 1.0)


def perturbations(model: EdgeModel, options: ChamferOptions = ChamferOptions()) -> np.ndarray:
    """`(options.num_perturbed, 3, 3)` similarities of the database frame, each a shift by
    `min_shift`–`max_shift` of the model's extent in a random direction, a rotation of up
    to `max_rotation_deg` and a scale change of up to `max_scale` about the model's centre,
    drawn from `options.seed`: a pose `H` perturbed is `H @ P`."""
    rng = np.random.default_rng(options.seed)
    centre, side = _extent(model)
    n = options.num_perturbed
    shift = rng.uniform(options.min_shift, options.max_shift, n) * side
    direction = rng.uniform(0, 2 * np.pi, n)
    angle = np.radians(rng.uniform(-options.max_rotation_deg, options.max_rotation_deg, n))
    scale = np.exp(rng.uniform(-1, 1, n) * np.log(options.max_scale))
    out = np.tile(np.eye(3), (n, 1, 1))
    cos, sin = scale * np.cos(angle), scale * np.sin(angle)
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = cos, -sin, sin, cos
    linear = out[:, :2, :2]
    out[:, :2, 2] = (
        centre
        - linear @ centre
        + shift[:, None] * np.stack([np.cos(direction), np.sin(direction)], axis=1)
    )
    return out


@dataclass(frozen=True)
class EdgeVerdict:
    """The edge test of one pose: its `score`, the `baseline` mean and `spread` (standard
    deviation) of the perturbed poses' scores (nan when the score or the model is too
    small for them to matter), and whether it passed (`verified`)."""

    score: float
    baseline: float
    spread: float
    verified: bool


def edge_test(
    model: EdgeModel,
    edges: QueryEdges,
    query_from_db: np.ndarray,
    options: ChamferOptions = ChamferOptions(),
) -> EdgeVerdict:
    """Whether the edges confirm a pose. The pose's `edge_score` `s` is compared with the
    scores of the same model under the `perturbations` of the pose, of mean `m` and standard
    deviation `σ` (what this model gets by chance from the clutter of this part of the
    query): verified when the model has `min_model_points` points, `s ≥ min_score`,
    `s − m ≥ min_margin` and `s − m ≥ min_z · σ`.

    Why these bars (measured, docs/benchmarks.md): on the low-texture benchmark the poses a
    rescue tests score 0.17–0.84 for the right drawing (38 candidates) and mostly below 0.3
    for the 2424 wrong ones; at `s ≥ 0.4` 22 right and 7 wrong pass, at 0.45 20 and 3, and
    the demo's `clock` scores 0.44 at its true pose. The baseline matters where the query
    is cluttered: at `s ≥ 0.3` it takes 26 wrong passes down to 14 (margin 0.25, z 4) and
    keeps 28 of the 29 right ones; on the demo's photos a wrong image placed where the
    right one is scores at most 0.22, within 0.11 of its baseline. `baseline` and `spread`
    are not measured (nan) when `s` or the model is below its bar.
    """
    h = np.asarray(query_from_db, np.float64)
    score = edge_score(model, edges, h, options)
    if model.size < options.min_model_points or score < options.min_score:
        return EdgeVerdict(score, float("nan"), float("nan"), False)  # no baseline needed
    scores = edge_scores(model, edges, h[None] @ perturbations(model, options), options)
    baseline, spread = float(scores.mean()), float(scores.std())
    margin = score - baseline
    verified = (
        score >= options.min_score
        and margin >= options.min_margin
        and margin >= options.min_z * spread
    )
    return EdgeVerdict(score, baseline, spread, bool(verified))


def refine_pose(
    model: EdgeModel,
    edges: QueryEdges,
    query_from_db: np.ndarray,
    options: ChamferOptions = ChamferOptions(),
    max_evaluations: int = 300,
) -> np.ndarray:
    """Polish a pose by minimising its `chamfer_cost` with Nelder–Mead over the 8 query
    coordinates of the model's bounding-box corners (a homography has 8 degrees of freedom;
    corners in pixels keep the simplex well scaled). Starts from `query_from_db` with steps
    of `tolerance_px` (query px); returns the `(3, 3)` pose of lower cost (the start when
    none is found)."""
    h = np.asarray(query_from_db, np.float64)
    if not model.size:
        return h
    low, high = model.points.min(axis=0), model.points.max(axis=0)
    box = np.array([[low[0], low[1]], [high[0], low[1]], [high[0], high[1]], [low[0], high[1]]])
    start = project_points(h, box)
    if not np.all(np.isfinite(start)):
        return h

    def pose(offsets: np.ndarray) -> np.ndarray | None:
        try:
            found = cv2.getPerspectiveTransform(
                box.astype(np.float32), (start + offsets.reshape(4, 2)).astype(np.float32)
            )
        except cv2.error:
            return None
        return found / found[2, 2] if abs(found[2, 2]) > 1e-12 else None

    def cost(offsets: np.ndarray) -> float:
        found = pose(offsets)
        return 1.0 if found is None else chamfer_cost(model, edges, found, options)

    step = options.tolerance_px / edges.scale
    simplex = np.vstack([np.zeros(8), np.eye(8) * step])
    result = minimize(
        cost,
        np.zeros(8),
        method="Nelder-Mead",
        options={"initial_simplex": simplex, "maxfev": max_evaluations, "xatol": 0.05},
    )
    best = pose(result.x)
    if best is None or result.fun >= cost(np.zeros(8)):
        return h
    return best
