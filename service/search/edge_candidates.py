"""The candidates the edges are asked about, read from the index and checked: each one's edge
model from its stored thumbnail (`chamfer.edge_model`) and, for a rescue, its tentative
matches with the query, formed as for keypoint verification (`candidates.candidate_matches`),
then `edge_verification.check_edges`. What `IndexView.check_edges` runs, on the shard that
holds the images when the index is sharded.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from concurrent.futures import Executor
from dataclasses import dataclass

import cv2
import numpy as np

from viewfinder.indexer.vocabulary import VocabularyTree
from viewfinder.service.search.candidates import candidate_matches
from viewfinder.service.search.chamfer import ChamferOptions, EdgeModel, QueryEdges, edge_model
from viewfinder.service.search.edge_verification import (
    EdgeCheck,
    EdgeOptions,
    EdgeRequest,
    check_edges,
    pose_hypotheses,
)
from viewfinder.service.search.hough import batched_pose_peaks
from viewfinder.service.search.query_terms import QueryTerms
from viewfinder.service.search.verification import VerificationOptions
from viewfinder.storage.index_store import IndexReader


@dataclass(frozen=True)
class EdgePlan:
    """How candidates are checked by their edges: the stage's `edges` options and the
    `verification` options their tentative matches are formed with."""

    edges: EdgeOptions
    verification: VerificationOptions


def compact_matches(db_keypoints: np.ndarray, matches: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A candidate's tentative matches `(K, 2)` rows `(query_index, db_index)` into its
    keypoints `(M, 4)` as the matched keypoints `(K, 4)` and matches `(K, 2)` into those:
    what an edge check needs of them, without the candidate's other keypoints."""
    matches = np.asarray(matches).reshape(-1, 2)
    rows = np.take(db_keypoints, matches[:, 1], axis=0)
    return rows, np.column_stack([matches[:, 0], np.arange(len(matches))])


def thumbnail_model(jpeg: bytes, width: int, options: ChamferOptions) -> EdgeModel | None:
    """The edge model of an image of `width` px from its JPEG thumbnail, in the image's own
    pixels; None when the thumbnail cannot be decoded."""
    grey = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
    if grey is None or not grey.size or width <= 0:
        return None
    return edge_model(grey, grey.shape[1] / width, options)


def known_matches(
    reader: IndexReader,
    tree: VocabularyTree,
    terms: QueryTerms,
    pks: Sequence[int],
    by_codes: bool,
    plan: EdgePlan,
    known: Mapping[int, tuple[np.ndarray, np.ndarray]] | None = None,
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """The tentative matches of each of `pks` with the query, by pk: those of `known`
    (`compact_matches`), the others read as verification reads them (`by_codes`)."""
    known = known or {}
    out = {pk: known[pk] for pk in pks if pk in known}
    unknown = [pk for pk in pks if pk not in known]
    if unknown:
        out.update(candidate_matches(reader, tree, terms, unknown, by_codes, plan.verification))
    return out


def pose_peaks(
    terms: QueryTerms,
    matches: Mapping[int, tuple[np.ndarray, np.ndarray]],
    sizes: Mapping[int, tuple[int, int]],
    plan: EdgePlan,
) -> dict[int, int]:
    """The matches in the fullest bin of each candidate's pose histogram (`hough.pose_peak`,
    with the verification's bins, all in one pass), by pk: its `matches` (keypoints and
    matches) with the query, its `(width, height)` in `sizes`."""
    pks = [pk for pk in sizes if pk in matches]
    peaks = batched_pose_peaks(
        terms.keypoints,
        [(*matches[pk], sizes[pk]) for pk in pks],
        plan.verification.hough,
    )
    return {pk: int(peak.size) for pk, peak in zip(pks, peaks, strict=True)}


def edge_checks(
    reader: IndexReader,
    tree: VocabularyTree,
    terms: QueryTerms,
    edges: QueryEdges,
    requests: Sequence[EdgeRequest],
    by_codes: bool,
    plan: EdgePlan,
    executor: Executor | None = None,
    known: Mapping[int, tuple[np.ndarray, np.ndarray]] | None = None,
) -> dict[int, EdgeCheck]:
    """The edge check of each request, by pk (`EdgeCheck.none()` for an image without a
    thumbnail or, in a rescue, without hypotheses). A request with a pose is tested at that
    pose; one without is given the hypotheses of its tentative matches with the query
    (`pose_hypotheses`): those verification formed, when `known` has them by pk (keypoints
    and matches, `compact_matches`), else read as verification reads them (`by_codes`).
    `executor`, when given, checks the candidates in parallel."""
    if not requests:
        return {}
    options = plan.edges
    thumbnails = reader.thumbnails([r.pk for r in requests])
    rescued = [r.pk for r in requests if r.query_from_db is None and r.pk in thumbnails]
    matches = known_matches(reader, tree, terms, rescued, by_codes, plan, known)

    def one(request: EdgeRequest) -> tuple[int, EdgeCheck]:
        jpeg = thumbnails.get(request.pk)
        if jpeg is None:
            return request.pk, EdgeCheck.none()
        points = None
        if request.query_from_db is not None:
            hypotheses = [np.asarray(request.query_from_db, np.float64)]
        elif request.pk in matches:
            db_keypoints, pairs = matches[request.pk]
            hypotheses = pose_hypotheses(
                terms.keypoints,
                db_keypoints,
                pairs,
                request.size,
                options.rescue,
                plan.verification.hough,
            )
            points = (
                np.asarray(terms.keypoints, np.float64)[pairs[:, 0], :2],
                np.asarray(db_keypoints, np.float64)[pairs[:, 1], :2],
            )
        else:
            hypotheses = []
        if not hypotheses:
            return request.pk, EdgeCheck.none()
        model = thumbnail_model(jpeg, request.size[0], options.chamfer)
        if model is None:
            return request.pk, EdgeCheck.none()
        check = check_edges(
            model, edges, hypotheses, request.size, points, options.chamfer, options.rescue
        )
        return request.pk, check

    found = executor.map(one, requests) if executor is not None else map(one, requests)
    return dict(found)
