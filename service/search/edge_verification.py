"""Edge verification of one candidate: the poses its few keypoint matches suggest, scored
by chamfer (`viewfinder.service.search.chamfer`), the best polished and tested.

Where it acts (`ChamferMode`): **rescue**, a candidate whose keypoint verification failed
may still have a handful of consistent matches, the fullest bin of Lowe's pose histogram
(`hough.pose_peak`). Each of them fixes a similarity pose on its own (a SIFT match carries
position, scale and orientation); two fix a similarity, three an affine map, four a
homography. Those hypotheses are scored by `edge_score`, the best (optionally polished by
`refine_pose`) is put to `edge_test`, and when it passes the candidate is verified by its
edges. **confirm**, a hit verified by few keypoint inliers must also pass the edge test at
its keypoint pose, or it is no longer verified.

Conventions are those of `viewfinder.service.search.geometry`. Pure: arrays in, result out.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import cv2
import numpy as np

from viewfinder.service.search.chamfer import (
    ChamferOptions,
    EdgeModel,
    EdgeVerdict,
    QueryEdges,
    edge_score,
    edge_test,
    refine_pose,
)
from viewfinder.service.search.geometry import is_plausible, reprojection_errors
from viewfinder.service.search.hough import HoughOptions, pose_peak


@dataclass(frozen=True)
class EdgeCheck:
    """What the edges say of one candidate: the `query_from_db` `(3, 3)` pose tested (None
    when there was none to test), its `verdict`, and `num_inliers`, the tentative matches
    within `inlier_px` of it."""

    query_from_db: np.ndarray | None
    verdict: EdgeVerdict | None
    num_inliers: int = 0

    @property
    def verified(self) -> bool:
        return self.verdict is not None and self.verdict.verified

    @classmethod
    def none(cls) -> EdgeCheck:
        return cls(None, None, 0)


class ChamferMode(str, Enum):
    """Where edge verification acts on a query's candidates."""

    OFF = "off"  # keypoints alone verify
    RESCUE = "rescue"  # a candidate keypoints could not verify may be verified by its edges
    CONFIRM = "confirm"  # a hit with few keypoint inliers must also pass the edge test
    ALL = "all"  # both


#: How a hit was verified (`Hit.verified_by`).
VERIFIED_BY = ("keypoints", "edges", "both")


@dataclass(frozen=True)
class RescueOptions:
    """Which poses a candidate's matches suggest, and how many are polished."""

    # Matches of the pose peak a candidate needs to be given hypotheses; matches.
    min_matches: int = 1
    # Single-match similarity poses tried at most (the peak's first matches); poses.
    max_single: int = 12
    # Best hypotheses polished by `refine_pose` (0: none; polishing also fits wrong shapes
    # onto the query's edges, docs/benchmarks.md); poses.
    num_refined: int = 0
    # Cost evaluations of each polish (Nelder–Mead); evaluations.
    refine_evaluations: int = 200
    # A tentative match is an inlier of the pose within this reprojection error; query px.
    inlier_px: float = 8.0


@dataclass(frozen=True)
class EdgeOptions:
    """The chamfer stage of a query: which candidates it checks and how."""

    chamfer: ChamferOptions = field(default_factory=ChamferOptions)  # edges, score, test
    rescue: RescueOptions = field(default_factory=RescueOptions)  # hypotheses of a rescue
    # Rescue runs only while fewer hits than this are verified by keypoints (1: only when
    # none is, where the query is a low-texture object, for whatever else could rank
    # among the keypoint-verified hits costs a check); hits.
    rescue_below: int = 1
    # Candidates whose fullest pose bin (`hough.pose_peak`) a rescue measures, most
    # tentative matches first; candidates.
    rescue_pool: int = 100
    # Of those, the candidates with the fullest bins a rescue checks; candidates.
    rescue_candidates: int = 10
    # A rescued hit's edge score must be within this of the best rescued hit's of the same
    # query (a ratio test between drawings: one that explains the view in part scores below
    # the one that explains all of it); share of model points.
    rival_margin: float = 0.15
    # With `confirm`, keypoint-verified hits with fewer inliers than this take the edge
    # test too; inliers.
    confirm_below: int = 20

    def __post_init__(self) -> None:
        if min(self.rescue_below, self.rescue_pool, self.rescue_candidates, self.confirm_below) < 0:
            raise ValueError(
                "rescue_below, rescue_pool, rescue_candidates and confirm_below must be ≥ 0"
            )


@dataclass(frozen=True)
class EdgeRequest:
    """A candidate the edges are asked about: its `pk`, its `(width, height)` px and, for
    a hit to confirm, its keypoint pose `query_from_db` `(3, 3)`; None asks for a rescue
    (hypotheses from its matches)."""

    pk: int
    size: tuple[int, int]
    query_from_db: np.ndarray | None = None


def similarity_from_match(query_kp: np.ndarray, db_kp: np.ndarray) -> np.ndarray:
    """The similarity pose `(3, 3)` one SIFT match fixes: scale `size_q / size_d`, rotation
    `angle_q − angle_d`, the database keypoint onto the query keypoint. Rows are `[x, y,
    size, angle_deg]` (`geometry` conventions)."""
    scale = float(query_kp[2]) / max(float(db_kp[2]), 1e-9)
    theta = np.radians(float(query_kp[3]) - float(db_kp[3]))
    linear = scale * np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    origin = np.asarray(query_kp[:2], np.float64) - linear @ np.asarray(db_kp[:2], np.float64)
    return _pose(linear, origin)


def _fitted(db_xy: np.ndarray, query_xy: np.ndarray) -> list[np.ndarray]:
    """Least-squares poses `(3, 3)` of a consistent group of `(n, 2)` point pairs: the
    similarity (n ≥ 2, in closed form: complex least squares on centred points), the affine
    map (n ≥ 3) and the homography (n ≥ 4, `cv2.findHomography`'s DLT); the degenerate
    ones left out."""
    n = len(db_xy)
    out = []
    if n < 2:
        return out
    src_mean, dst_mean = db_xy.mean(axis=0), query_xy.mean(axis=0)
    src = (db_xy - src_mean) @ np.array([1.0, 1j])
    dst = (query_xy - dst_mean) @ np.array([1.0, 1j])
    norm = float(np.sum(np.abs(src) ** 2))
    if norm > 1e-9:
        a = complex(np.sum(np.conj(src) * dst) / norm)
        linear = np.array([[a.real, -a.imag], [a.imag, a.real]])
        out.append(_pose(linear, dst_mean - linear @ src_mean))
    if n >= 3:
        design = np.column_stack([db_xy, np.ones(n)])
        solution, _, rank, _ = np.linalg.lstsq(design, query_xy, rcond=None)
        if rank == 3:
            out.append(_pose(solution[:2].T, solution[2]))
    if n >= 4:
        found, _ = cv2.findHomography(db_xy.astype(np.float32), query_xy.astype(np.float32), 0)
        if found is not None and abs(found[2, 2]) > 1e-12:
            out.append(found / found[2, 2])
    return out


def _pose(linear: np.ndarray, translation: np.ndarray) -> np.ndarray:
    pose = np.eye(3)
    pose[:2, :2] = linear
    pose[:2, 2] = translation
    return pose


def pose_hypotheses(
    query_keypoints: np.ndarray,
    db_keypoints: np.ndarray,
    matches: np.ndarray,
    db_size: tuple[float, float],
    options: RescueOptions = RescueOptions(),
    hough: HoughOptions = HoughOptions(),
) -> list[np.ndarray]:
    """The poses `(3, 3)` a candidate's tentative matches `(K, 2)` suggest: those of the
    matches in the fullest pose bin (`pose_peak`), when it holds `options.min_matches`:
    one similarity per match (at most `max_single`) and the least-squares fits of the
    group. Plausible poses only (`is_plausible`); empty when the peak is too small."""
    matches = np.asarray(matches).reshape(-1, 2)
    peak = pose_peak(query_keypoints, db_keypoints, matches, db_size, hough)
    if peak.size < max(options.min_matches, 1):
        return []
    group = matches[peak]
    query_kp = np.asarray(query_keypoints, np.float64)[group[:, 0]]
    db_kp = np.asarray(db_keypoints, np.float64)[group[:, 1]]
    poses = _fitted(db_kp[:, :2], query_kp[:, :2])
    poses += [similarity_from_match(q, d) for q, d in zip(query_kp, db_kp, strict=True)][
        : options.max_single
    ]
    return [p for p in poses if is_plausible(p, db_size[0], db_size[1])]


def check_edges(
    model: EdgeModel,
    edges: QueryEdges,
    hypotheses: list[np.ndarray],
    db_size: tuple[float, float],
    match_points: tuple[np.ndarray, np.ndarray] | None = None,
    options: ChamferOptions = ChamferOptions(),
    rescue: RescueOptions = RescueOptions(),
) -> EdgeCheck:
    """Test the best of `hypotheses` (poses `(3, 3)`) against the edges: each is scored by
    `edge_score`, the best `rescue.num_refined` are polished (`refine_pose`, kept when
    plausible), and the best of all goes to `edge_test`. `match_points`, the `(K, 2)` query
    and database points of the candidate's tentative matches, count the pose's inliers.
    `EdgeCheck.none()` without hypotheses."""
    if not hypotheses:
        return EdgeCheck.none()
    scored = sorted(
        ((edge_score(model, edges, h, options), i) for i, h in enumerate(hypotheses)),
        key=lambda pair: (-pair[0], pair[1]),
    )
    best_score, best = scored[0][0], hypotheses[scored[0][1]]
    for _, i in scored[: rescue.num_refined]:
        polished = refine_pose(model, edges, hypotheses[i], options, rescue.refine_evaluations)
        if not is_plausible(polished, db_size[0], db_size[1]):
            continue
        score = edge_score(model, edges, polished, options)
        if score > best_score:
            best_score, best = score, polished
    verdict = edge_test(model, edges, best, options)
    inliers = 0
    if match_points is not None and len(match_points[0]):
        inliers = int(np.count_nonzero(reprojection_errors(best, *match_points) < rescue.inlier_px))
    return EdgeCheck(best, verdict, inliers)
