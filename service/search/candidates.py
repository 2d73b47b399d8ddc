"""The shortlist's candidates for spatial verification: their tentative matches with the
query, read from the index, and their verification in waves that stop once the rest cannot
enter the top hits.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Sequence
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

#: Candidates below which a part of the descriptor matching is not worth a thread of its own.
MIN_PART = 8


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
    candidates: Sequence[Candidate],
    plan: VerifyPlan,
    query: QueryKeypoints,
    executor: Executor | None = None,
) -> dict[int, Verification]:
    """Verify candidates, by pk, skipping those that cannot reach the top `plan.top_k`.

    A candidate's inliers are at most its tentative matches, and a verified hit's score is
    its inliers plus a bag-of-words score below 1. So candidates are verified in waves, most
    matches first, and once `top_k` hits are verified with at least `t` inliers, a candidate
    with `m + 1 < t` matches can only rank below all of them and is left unverified: the
    top `top_k` are exactly those of verifying everything. Results are as verifying each
    candidate on its own, in any order (the verifiers are deterministic); `executor`, when
    given, verifies a wave in parallel (OpenCV and NumPy release the GIL). With
    `plan.max_pairs`, each verification that finds a model carries its inlier pairs
    (`inlier_pairs`, in the original pixels of the query's and the candidate's keypoints).
    """
    ordered = sorted(candidates, key=lambda c: -len(c.matches))
    min_inliers = plan.options.min_inliers
    verified: list[int] = []
    out: dict[int, Verification] = {}
    peaks: dict[int, np.ndarray] = {}
    if VerifyMode(plan.mode) is VerifyMode.RANSAC and plan.options.prefilter:
        # The prefilter's pose peaks of every candidate that can reach `min_inliers`, in
        # one pass (`batched_pose_peaks`): the same peaks as one call per candidate.
        able = [c for c in ordered if len(c.matches) >= min_inliers]
        found = batched_pose_peaks(
            query.keypoints, [(c.keypoints, c.matches, c.size) for c in able], plan.options.hough
        )
        peaks = {c.pk: peak for c, peak in zip(able, found, strict=True)}

    def one(candidate: Candidate) -> tuple[int, Verification]:
        result = verify_matches(
            plan.mode,
            query,
            candidate.keypoints,
            candidate.matches,
            candidate.size,
            plan.options,
            peaks.get(candidate.pk),
        )
        if plan.max_pairs and result.found:
            kept = (query.keypoints, candidate.keypoints, candidate.matches, result.inliers)
            result = replace(result, inlier_pairs=inlier_pairs(*kept, plan.max_pairs))
        return candidate.pk, result

    wave = max(8, 4 * (os.cpu_count() or 1))  # candidates per wave: keeps every thread busy
    for start in range(0, len(ordered), wave):
        batch = ordered[start : start + wave]
        if len(verified) >= plan.top_k:
            bar = sorted(verified, reverse=True)[plan.top_k - 1]
            batch = [c for c in batch if len(c.matches) + 1 >= bar]
            if not batch:
                break
        for pk, result in executor.map(one, batch) if executor is not None else map(one, batch):
            out[pk] = result
            if result.num_inliers >= min_inliers:
                verified.append(result.num_inliers)
    return out


def candidate_matches(
    reader: IndexReader,
    tree: VocabularyTree,
    terms: QueryTerms,
    pks: list[int],
    by_codes: bool,
    options: VerificationOptions,
    executor: Executor | None = None,
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Per candidate pk: its keypoints `(M, 4)` and the tentative matches `(K, 2)` between
    the query and it, by descriptor codes when `by_codes`, the index keeps them and the
    query has descriptors or codes; by shared words otherwise. `executor`, when given,
    matches the codes of parts of the candidates in parallel (the same matches: each
    candidate's depend on the query and on it alone)."""
    geometry = reader.keypoints(pks)
    code = tree.code
    words = terms.words
    by_codes = (
        by_codes and code is not None and (terms.descriptors is not None or terms.codes is not None)
    )
    codes = reader.descriptor_codes(pks) if by_codes else {}
    out = {
        pk: (geometry[pk][0], tentative_matches(words, geometry[pk][1], options.matching))
        for pk in pks
        if pk in geometry and pk not in codes
    }
    coded = [pk for pk in pks if pk in geometry and pk in codes]
    if coded and code is not None:
        databases = [(geometry[pk][1], codes[pk]) for pk in coded]
        found = code_matches(tree, terms, databases, options.descriptor_matching, executor)
        out.update({pk: (geometry[pk][0], m) for pk, m in zip(coded, found, strict=True)})
    return out


def code_matches(
    tree: VocabularyTree,
    terms: QueryTerms,
    databases: list[tuple[np.ndarray, np.ndarray]],
    matching: DescriptorMatchingOptions,
    executor: Executor | None = None,
) -> list[np.ndarray]:
    """The descriptor-code matches `(K, 2)` of the query with each database image, given
    as its words `(M,)` and codes; with `executor`, in one part per core, in parallel
    (NumPy's products and reductions release the GIL)."""
    code = tree.code
    assert code is not None
    cells = tree.word_cells(matching.cell_level)
    words = terms.words
    if terms.descriptors is not None:
        query_cells = tree.assign_cells(
            terms.descriptors, words, matching.cell_level, matching.query_cells
        )
        query_codes = code.decode(code.encode(terms.descriptors))
    else:  # an indexed image: its own cells only (multiple assignment needs descriptors)
        query_cells = cells[np.asarray(words)][:, None].astype(np.int32)
        query_codes = code.decode(terms.codes)
    celled = [(cells[db_words], db_codes) for db_words, db_codes in databases]

    def matched(part: list[tuple[np.ndarray, np.ndarray]]) -> list[np.ndarray]:
        return match_descriptors(
            query_cells, query_codes, part, matching, decode_rows=code.decode_rows
        )

    parts = os.cpu_count() or 1
    if executor is None or parts < 2 or len(celled) < parts * MIN_PART:
        return matched(celled)
    bounds = np.linspace(0, len(celled), parts + 1).round().astype(int).tolist()
    pieces = [celled[lo:hi] for lo, hi in itertools.pairwise(bounds)]
    return [m for found in executor.map(matched, pieces) for m in found]
