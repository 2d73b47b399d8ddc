"""The shortlist's candidates for spatial verification: their tentative matches with the
query, read from the index, and their verification, a chunk of candidates matched while the
threads fit the previous one, which stops once the rest cannot enter the top hits.
"""

from __future__ import annotations

import heapq
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import Executor
from dataclasses import dataclass, replace

import numpy as np

from viewfinder.indexer.vocabulary import VocabularyTree
from viewfinder.service.search.descriptor_matching import (
    DescriptorMatchingOptions,
    match_descriptors,
)
from viewfinder.service.search.hough import batched_pose_peaks
from viewfinder.service.search.matching import tentative_matches
from viewfinder.service.search.query_terms import QueryTerms
from viewfinder.service.search.verification import (
    QueryKeypoints,
    Verification,
    VerificationOptions,
    VerifyMode,
    inlier_pairs,
    verify_matches,
)
from viewfinder.storage.index_store import IndexReader


@dataclass(frozen=True)
class Candidate:
    """A candidate to verify: its internal `pk`, its `keypoints` `(M, 4) float32`, the
    tentative matches `(K, 2) int` with the query and its `(width, height)` px."""

    pk: int
    keypoints: np.ndarray
    matches: np.ndarray
    size: tuple[int, int]


@dataclass(frozen=True)
class VerifyPlan:
    """How a shortlist is verified: the verifier, its options and the hits wanted."""

    mode: VerifyMode
    options: VerificationOptions
    top_k: int
    # Inlier pairs kept with each verification that finds a model (`inlier_pairs`); 0 keeps
    # none, and costs nothing.
    max_pairs: int = 0


def verify_candidates(
    chunks: Iterable[Sequence[Candidate]],
    plan: VerifyPlan,
    query: QueryKeypoints,
    executor: Executor | None = None,
) -> dict[int, Verification]:
    """Verify candidates, by pk, skipping those that cannot reach the top `plan.top_k`.

    A candidate's inliers are at most its tentative matches, and a verified hit's score is
    its inliers plus a bag-of-words score below 1. So once `top_k` hits are verified with
    at least `t` inliers, a candidate with `m + 1 < t` matches can only rank below all of
    them and is left unverified: the top `top_k` are exactly those of verifying everything.
    The candidates come in `chunks`, and the bar a chunk's candidates meet is that of the
    chunks before it, so that results are as verifying each candidate on its own (the
    verifiers are deterministic), with or without `executor`, whatever the threads' timing.
    `executor`, when given, fits a chunk's candidates in parallel (OpenCV and NumPy release
    the GIL) while this thread takes the next chunk from `chunks`: a generator that matches
    each chunk as it is asked for (`IndexView.verify`) matches the next chunk while the
    threads fit this one. Waiting for a chunk's results, this thread fits those no thread
    has started yet. With `plan.max_pairs`, each verification that finds a model
    carries its inlier pairs (`inlier_pairs`, in the original pixels of the query's and the
    candidate's keypoints).
    """
    min_inliers = plan.options.min_inliers
    prefilter = VerifyMode(plan.mode) is VerifyMode.RANSAC and plan.options.prefilter
    out: dict[int, Verification] = {}
    best: list[int] = []  # the `top_k` most inliers verified so far (a min-heap)

    def one(candidate: Candidate, peak: np.ndarray | None) -> tuple[int, Verification]:
        result = verify_matches(
            plan.mode,
            query,
            candidate.keypoints,
            candidate.matches,
            candidate.size,
            plan.options,
            peak,
        )
        if plan.max_pairs and result.found:
            kept = (query.keypoints, candidate.keypoints, candidate.matches, result.inliers)
            result = replace(result, inlier_pairs=inlier_pairs(*kept, plan.max_pairs))
        return candidate.pk, result

    def record(found: tuple[int, Verification]) -> None:
        pk, result = found
        out[pk] = result
        if result.num_inliers >= min_inliers:
            (heapq.heappush if len(best) < plan.top_k else heapq.heappushpop)(
                best, result.num_inliers
            )

    def fitted(
        candidate: Candidate, peak: np.ndarray | None
    ) -> Callable[[], tuple[int, Verification]]:
        """The candidate's result, when asked for: fitted by a thread of `executor`, or by
        this one if no thread has started it by then."""
        if executor is None:
            done = one(candidate, peak)
            return lambda: done
        future = executor.submit(one, candidate, peak)
        return lambda: one(candidate, peak) if future.cancel() else future.result()

    # The previous chunk's results, recorded once the next chunk is at hand.
    pending: list[Callable[[], tuple[int, Verification]]] = []
    for chunk in chunks:
        for result in pending:
            record(result())
        ordered = sorted(chunk, key=lambda c: -len(c.matches))  # the longest fits first
        if 0 < plan.top_k <= len(best):
            ordered = [c for c in ordered if len(c.matches) + 1 >= best[0]]
        peaks: dict[int, np.ndarray] = {}
        if prefilter:
            # The prefilter's pose peaks of the chunk's candidates that can reach
            # `min_inliers`, in one pass (`batched_pose_peaks`): the same peaks as one call
            # per candidate.
            able = [c for c in ordered if len(c.matches) >= min_inliers]
            kept = [(c.keypoints, c.matches, c.size) for c in able]
            found = batched_pose_peaks(query.keypoints, kept, plan.options.hough)
            peaks = {c.pk: peak for c, peak in zip(able, found, strict=True)}
        pending = [fitted(candidate, peaks.get(candidate.pk)) for candidate in ordered]
    for result in pending:
        record(result())
    return out


def candidate_matches(
    reader: IndexReader,
    tree: VocabularyTree,
    terms: QueryTerms,
    pks: list[int],
    by_codes: bool,
    options: VerificationOptions,
    side: QuerySide | None = None,
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Per candidate pk: its keypoints `(M, 4)` and the tentative matches `(K, 2)` between
    the query and it, by descriptor codes when `by_codes`, the index keeps them and the
    query has descriptors or codes; by shared words otherwise. `side`, when given, is
    `query_side(tree, terms, options.descriptor_matching)`, for a query matched against
    several groups of candidates."""
    geometry = reader.keypoints(pks)
    code = tree.code
    words = terms.words
    by_codes = matches_by_codes(tree, terms, by_codes)
    codes = reader.descriptor_codes(pks) if by_codes else {}
    out = {
        pk: (geometry[pk][0], tentative_matches(words, geometry[pk][1], options.matching))
        for pk in pks
        if pk in geometry and pk not in codes
    }
    coded = [pk for pk in pks if pk in geometry and pk in codes]
    if coded and code is not None:
        databases = [(geometry[pk][1], codes[pk]) for pk in coded]
        found = code_matches(tree, terms, databases, options.descriptor_matching, side)
        out.update({pk: (geometry[pk][0], m) for pk, m in zip(coded, found, strict=True)})
    return out


def matches_by_codes(tree: VocabularyTree, terms: QueryTerms, by_codes: bool) -> bool:
    """Whether `candidate_matches` matches descriptor codes: asked (`by_codes`), the index
    keeps codes and the query has descriptors or codes."""
    has_codes = terms.descriptors is not None or terms.codes is not None
    return by_codes and tree.code is not None and has_codes


@dataclass(frozen=True)
class QuerySide:
    """The query's side of descriptor matching: the cells each query feature is searched in
    `(N, a) int32` and its decoded codes `(N, d) float32` (`match_descriptors`)."""

    cells: np.ndarray
    codes: np.ndarray


def query_side(
    tree: VocabularyTree, terms: QueryTerms, matching: DescriptorMatchingOptions
) -> QuerySide:
    """The query's cells and codes for descriptor matching under `matching`: a query with
    descriptors is assigned `matching.query_cells` cells each (multiple assignment), an
    indexed image its own cells only (multiple assignment needs descriptors)."""
    code = tree.code
    assert code is not None
    if terms.descriptors is not None:
        cells = tree.assign_cells(
            terms.descriptors, terms.words, matching.cell_level, matching.query_cells
        )
        return QuerySide(cells, code.decode(code.encode(terms.descriptors)))
    word_cells = tree.word_cells(matching.cell_level)
    return QuerySide(
        word_cells[np.asarray(terms.words)][:, None].astype(np.int32), code.decode(terms.codes)
    )


def code_matches(
    tree: VocabularyTree,
    terms: QueryTerms,
    databases: list[tuple[np.ndarray, np.ndarray]],
    matching: DescriptorMatchingOptions,
    side: QuerySide | None = None,
) -> list[np.ndarray]:
    """The descriptor-code matches `(K, 2)` of the query with each database image, given
    as its words `(M,)` and codes; `side` is `query_side(tree, terms, matching)` (computed
    here when None)."""
    code = tree.code
    assert code is not None
    side = side if side is not None else query_side(tree, terms, matching)
    cells = tree.word_cells(matching.cell_level)
    celled = [(cells[db_words], db_codes) for db_words, db_codes in databases]
    return match_descriptors(side.cells, side.codes, celled, matching, decode=code.decode)
