"""What a query answers: its hits (`Hit`), the result (`SearchResult`), and the re-ranking
that orders verified candidates before the others, and those with a model too weak to
verify before the rest (`order_candidates`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from viewfinder.service.search.edge_verification import EdgeCheck
from viewfinder.service.search.verification import Verification, project_outline
from viewfinder.storage.catalogue import ImageRecord


@dataclass(frozen=True)
class Hit:
    """One result. `query_from_db` `(3, 3) float64` maps database pixels into the query;
    `polygon` `(4, 2) float64` is the database image's outline in query pixels.

    A hit is `verified` by its keypoints (at least `min_inliers` inliers), by its edges
    (`viewfinder.service.search.chamfer`: a pose from a few matches that the database
    image's edges confirm), or by both: `verified_by` says which ("keypoints", "edges",
    "both"; None when unverified). A hit verified by its edges alone ranks as one with
    `min_inliers` inliers and, among its equals, by its edge score (`score = min_inliers +
    edge score`, the share of its edge points on the query's edges: before every unverified
    candidate, those with weak inliers included, `order_candidates`); its `num_inliers` are
    the tentative matches its pose explains, fewer than `min_inliers`.

    `matches`, with `SearchOptions.return_matches` and for a hit verified by its keypoints
    (None otherwise, and for one verified by its edges alone), are its inliers: `(M, 4)
    float64` rows `[query_x, query_y, db_x, db_y]`, in original pixels of the query (EXIF
    orientation applied, the frame of `polygon`) and of the database image (the frame of
    `width × height` and of `query_from_db`'s domain). A hit with more than
    `MAX_INLIER_PAIRS` (500) inliers carries that many of them, at an even stride over the
    verifier's order: a deterministic, spatially spread subset
    (`verification.inlier_pairs`)."""

    image_id: str
    score: float  # ranking score: inliers + bow_score (or edge score) when verified
    bow_score: float
    num_inliers: int
    query_from_db: np.ndarray | None
    polygon: np.ndarray | None
    metadata: dict[str, Any]
    width: int
    height: int
    verified: bool = False  # by keypoints, edges or both (`verified_by`)
    matches: np.ndarray | None = None  # (M, 4) float64 inlier pairs, see above
    verified_by: str | None = None  # "keypoints", "edges", "both"; None when unverified


@dataclass(frozen=True)
class SearchResult:
    hits: list[Hit]
    timing_ms: dict[str, float]  # by stage (`STAGES`; `load` for an indexed image)
    num_query_features: int
    query_width: int  # px, EXIF orientation applied
    query_height: int
    # The shards of a sharded index that did not answer: the hits are the others' (partial).
    missing_shards: tuple[str, ...] = ()


def order_candidates(
    bow_scores: np.ndarray,
    num_inliers: np.ndarray,
    min_inliers: int,
    weak_inliers: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Re-rank by inliers (Philbin et al., CVPR 2007, §5): images with at least
    `min_inliers` come first by inlier count, then the others by the inliers of a model too
    weak to verify (`weak_inliers`, `Verification.weak_inliers`: a few matches that agree
    on one pose are more evidence than none), then in bag-of-words order.

    `(K,)` arrays in bag-of-words order → `(order (K,) int64, score (K,) float64)` where
    `score = inliers + bow` for verified images and `bow` (≤ 1) otherwise.

    A query with edge verification passes the inliers and tiebreaks of `edge_stage`
    (`EdgeStage.ranked_inliers`, `EdgeStage.tiebreaks`): a hit verified by its edges alone
    comes as `min_inliers` inliers with its edge score for `bow`, so it ranks after every
    hit with more keypoint inliers and before every unverified candidate, those with weak
    inliers included (a verified image's weak inliers are not counted).
    """
    verified = num_inliers >= min_inliers
    score = np.where(verified, num_inliers + bow_scores, bow_scores)
    weak = np.zeros(score.size) if weak_inliers is None else np.where(verified, 0, weak_inliers)
    order = np.lexsort((np.arange(score.size), -score, -weak, ~verified))
    return order, score


def make_hit(
    record: ImageRecord,
    score: float,
    bow: float,
    found: Verification | None,
    edges: EdgeCheck | None,
    verified_by: str | None,
) -> Hit:
    """The hit of `record`, its keypoint verification `found` and edge check `edges` (each
    None when not run), verified as `verified_by` says (None: unverified)."""
    transform, inliers, pairs = None, 0, None
    if verified_by == "edges" and edges is not None:
        transform, inliers = edges.query_from_db, edges.num_inliers
    elif verified_by is not None and found is not None:
        transform, inliers = found.query_from_db, found.num_inliers
        pairs = found.inlier_pairs
    verified = transform is not None
    return Hit(
        record.image_id,
        score,
        bow,
        inliers if verified else 0,
        transform,
        project_outline(transform, record.width, record.height) if verified else None,
        record.metadata,
        record.width,
        record.height,
        verified,
        pairs if verified else None,
        verified_by if verified else None,
    )
