"""The query pipeline: features → words → tf-idf ranking → metadata filter → shortlist →
tentative matches → spatial verification → re-ranked hits.

`run_query` answers one query from one read transaction of the index (an `IndexReader`)
and the matching in-memory `IndexSnapshot`; `VisualIndex.search` supplies both.
`run_indexed_query` does the same for an image already in the index, from what the index
stores of it (see `viewfinder.service.search.query_terms`).
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from concurrent.futures import Executor
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import numpy as np

from viewfinder.indexer.features import Features
from viewfinder.indexer.thread_limits import SharedOneThread
from viewfinder.indexer.vocabulary import VocabularyTree
from viewfinder.indexer.weighting import WeightingOptions
from viewfinder.service.search.descriptor_matching import match_descriptors
from viewfinder.service.search.expansion import ExpansionOptions, expansion_hits, features_in_view
from viewfinder.service.search.matching import tentative_matches
from viewfinder.service.search.metadata_filter import MetadataFilter
from viewfinder.service.search.query_terms import (
    IndexedFeatures,
    QueryTerms,
    features_terms,
    indexed_image_terms,
    signatures_in_postings,
)
from viewfinder.service.search.region import Roi
from viewfinder.service.search.scoring import (
    Norm,
    QueryVector,
    Ranking,
    ScoringOptions,
    feature_word_positions,
    query_vector,
    score_hamming,
    score_postings,
    top_candidates,
    within_budget,
)
from viewfinder.service.search.snapshot import IndexSnapshot
from viewfinder.service.search.verification import (
    Verification,
    VerificationOptions,
    project_outline,
    verify_matches,
)
from viewfinder.storage.catalogue import ImageRecord
from viewfinder.storage.index_store import IndexReader
from viewfinder.storage.inverted_file import Postings


class VerifyMode(str, Enum):
    """Spatial verification of the shortlist."""

    NONE = "none"  # bag-of-words ranking only
    RANSAC = "ransac"  # OpenCV USAC MAGSAC homography
    HOUGH = "hough"  # Lowe's 4-D pose voting, then a least-squares affine and homography


class MatchingMode(str, Enum):
    """How tentative matches are formed for verification."""

    DESCRIPTORS = "descriptors"  # nearest-neighbour descriptor codes (when the index keeps them)
    WORDS = "words"  # shared visual words


@dataclass(frozen=True)
class SearchOptions:
    """Per-query settings."""

    top_k: int = 10  # hits returned
    shortlist: int = 100  # bag-of-words candidates passed to spatial verification
    verify: VerifyMode = VerifyMode.RANSAC
    # Tentative matches for verification; an index without descriptor codes uses words.
    matching: MatchingMode = MatchingMode.DESCRIPTORS
    scoring: ScoringOptions = ScoringOptions()  # tf-idf ranking
    # Matching, verifiers and the inliers a verified hit needs (`min_inliers`).
    verification: VerificationOptions = field(default_factory=VerificationOptions)
    # Only images whose metadata passes are shortlisted (empty: every image).
    metadata_filter: MetadataFilter = MetadataFilter()
    # With a filter, the best this many bag-of-words candidates are filtered, and the
    # shortlist taken from those that pass (their records are read anyway, in one query).
    filter_pool: int = 2000
    verified_only: bool = False  # leave out hits that verification did not confirm
    # Average query expansion from the verified hits (`viewfinder.service.search.expansion`):
    # rank again with their features added, verify the new shortlist's unverified candidates.
    expand: bool = False
    expansion: ExpansionOptions = ExpansionOptions()

    def __post_init__(self) -> None:
        # Plain strings are accepted and checked: ValueError names the bad value.
        object.__setattr__(self, "verify", VerifyMode(self.verify))
        object.__setattr__(self, "matching", MatchingMode(self.matching))
        if self.top_k < 1 or self.shortlist < 1 or self.filter_pool < 1:
            raise ValueError("top_k, shortlist and filter_pool must be at least 1")

    @property
    def min_inliers(self) -> int:
        return self.verification.min_inliers


@dataclass(frozen=True)
class Hit:
    """One result. `query_from_db` `(3, 3) float64` maps database pixels into the query;
    `polygon` `(4, 2) float64` is the database image's outline in query pixels."""

    image_id: str
    score: float  # ranking score: inliers + bow_score when verified, else bow_score
    bow_score: float
    num_inliers: int
    query_from_db: np.ndarray | None
    polygon: np.ndarray | None
    metadata: dict[str, Any]
    width: int
    height: int
    verified: bool = False  # spatial verification found at least `min_inliers` inliers


@dataclass(frozen=True)
class SearchResult:
    hits: list[Hit]
    timing_ms: dict[str, float]  # decode_extract (or load), quantize, rank, verify, total
    num_query_features: int
    query_width: int  # px, EXIF orientation applied
    query_height: int


def order_candidates(
    bow_scores: np.ndarray, num_inliers: np.ndarray, min_inliers: int
) -> tuple[np.ndarray, np.ndarray]:
    """Re-rank by inliers (Philbin et al., CVPR 2007, §5): images with at least
    `min_inliers` come first by inlier count, the rest keep their bag-of-words order.

    `(K,)` arrays in bag-of-words order → `(order (K,) int64, score (K,) float64)` where
    `score = inliers + bow` for verified images and `bow` (≤ 1) otherwise.
    """
    verified = num_inliers >= min_inliers
    score = np.where(verified, num_inliers + bow_scores, bow_scores)
    order = np.lexsort((np.arange(score.size), -score))
    return order, score


def rank(
    reader: IndexReader,
    snapshot: IndexSnapshot,
    query_words: np.ndarray,
    shortlist: int,
    weighting: WeightingOptions,
    options: ScoringOptions = ScoringOptions(),
    query_signatures: np.ndarray | None = None,
    indexed: Sequence[IndexedFeatures] = (),
) -> Ranking:
    """The `shortlist` best images for a query given by its `(N,) int32` visual words and
    the `indexed` features of images already in the index (an indexed image searched for,
    or the verified hits of query expansion), whose words join the query's.

    With `query_signatures` `(N,) uint64` (the query features' Hamming signatures, not
    needed when `N = 0`), and when `options.hamming` is on, the norm is L2 and every
    posting read carries signatures, images are scored by Hamming embedding (plus
    `options.tfidf_weight` times their tf-idf cosine); otherwise by tf-idf. The `indexed`
    features take their signatures from their images' postings, among those read. At most
    `options.max_postings` postings are read, of the rarest words (`within_budget`).
    """
    norm = Norm(options.norm)
    query_words = np.asarray(query_words)
    words = (
        np.concatenate([query_words, *(f.kept_words for f in indexed)]) if indexed else query_words
    )
    query = within_budget(
        query_vector(words, snapshot.idf, weighting, norm),
        snapshot.num_images,
        options.max_postings,
    )
    if not query.words.size:
        return Ranking.empty()
    postings = reader.read_postings(query.words)
    norms = snapshot.norms(norm is Norm.L1)
    signatures = None
    if options.hamming and norm is Norm.L2 and postings.signatures is not None:
        signatures = _ranking_signatures(postings, query, query_words, query_signatures, indexed)
    positions = feature_word_positions(query, words)
    if signatures is not None:
        # One pass: the Hamming votes plus `options.tfidf_weight` times the tf-idf cosine.
        scores = score_hamming(
            query,
            positions,
            signatures,
            postings.word_index,
            postings.image_pks,
            postings.tfs,
            postings.signatures,
            norms,
            snapshot.alive,
            weighting,
            options,
        )
    else:
        scores = score_postings(
            query,
            postings.word_index,
            postings.image_pks,
            postings.tfs,
            norms,
            snapshot.alive,
            weighting,
            norm,
        )
    return top_candidates(scores, shortlist, int(postings.image_pks.size))


def _ranking_signatures(
    postings: Postings,
    query: QueryVector,
    query_words: np.ndarray,
    query_signatures: np.ndarray | None,
    indexed: Sequence[IndexedFeatures],
) -> np.ndarray | None:
    """The signatures of the query's features then of every `indexed` feature, in the
    order of `rank`'s words; None when one of them is not known."""
    if query_words.size and query_signatures is None:
        return None
    parts = [np.asarray(query_signatures, np.uint64)] if query_words.size else []
    for features in indexed:
        own = signatures_in_postings(
            postings, features.pk, feature_word_positions(query, features.words)
        )
        if own is None:
            return None
        parts.append(own[features.keep])
    return np.concatenate(parts) if parts else np.zeros(0, np.uint64)


#: A query's matrix products are small (tens of query rows against a cell's codes), so BLAS
#: threads only add their start-up and spinning to every product, and they contend with
#: the verification threads and other queries for the same cores: on a busy 2-core machine a
#: `(60, 32) @ (32, 1900)` float32 product measured 35 ms with OpenBLAS's threads against
#: 1.5 ms on one. Queries run inside `single_threaded_blas()`.
single_threaded_blas = SharedOneThread("blas")


def run_query(
    reader: IndexReader,
    snapshot: IndexSnapshot,
    tree: VocabularyTree,
    weighting: WeightingOptions,
    features: Features,
    options: SearchOptions = SearchOptions(),
    roi: Roi | None = None,
    extract_ms: float = 0.0,
    executor: Executor | None = None,
) -> SearchResult:
    """Answer one query with its `features`, everything read through `reader`.

    `snapshot` must be the scoring state of the state `reader` sees; `executor`, when
    given, verifies candidates in parallel (OpenCV and NumPy release the GIL).
    """
    with single_threaded_blas():
        return _run_query(
            reader, snapshot, tree, weighting, features, options, roi, extract_ms, executor
        )


def _run_query(
    reader: IndexReader,
    snapshot: IndexSnapshot,
    tree: VocabularyTree,
    weighting: WeightingOptions,
    features: Features,
    options: SearchOptions,
    roi: Roi | None,
    extract_ms: float,
    executor: Executor | None,
) -> SearchResult:
    if roi is not None:
        features = features.within(roi)
    timing = {"decode_extract": extract_ms}
    t = time.perf_counter()
    words = tree.quantize(features.descriptors)
    signatures = tree.signatures(features.descriptors, words) if options.scoring.hamming else None
    extra_words = extra_signatures = None
    if options.scoring.multiple_assignment > 1:
        feature, extra_words = tree.nearby_words(
            features.descriptors,
            words,
            options.scoring.multiple_assignment,
            options.scoring.assignment_ratio,
        )
        if signatures is not None:
            extra_signatures = tree.signatures(features.descriptors[feature], extra_words)
    timing["quantize"] = (time.perf_counter() - t) * 1e3
    return run_terms(
        reader,
        snapshot,
        tree,
        weighting,
        features_terms(features, words, signatures, extra_words, extra_signatures, roi),
        options,
        timing,
        executor,
    )


def run_indexed_query(
    reader: IndexReader,
    snapshot: IndexSnapshot,
    tree: VocabularyTree,
    weighting: WeightingOptions,
    image_id: str,
    max_side: int,
    options: SearchOptions = SearchOptions(),
    exclude_self: bool = True,
    executor: Executor | None = None,
) -> SearchResult | None:
    """Search with the live indexed image `image_id`, from what the index stores of it
    (`indexed_image_terms`; `max_side` is the index's `DecodeOptions.max_side`); the image
    itself is left out of the hits when `exclude_self`. None when it is not indexed."""
    t = time.perf_counter()
    record = reader.get_image(image_id)
    terms = indexed_image_terms(reader, record.pk, record, max_side) if record is not None else None
    if record is None or terms is None:
        return None
    timing = {"load": (time.perf_counter() - t) * 1e3}
    with single_threaded_blas():
        return run_terms(
            reader,
            snapshot,
            tree,
            weighting,
            terms,
            options,
            timing,
            executor,
            exclude=frozenset({record.pk}) if exclude_self else frozenset(),
        )


def run_terms(
    reader: IndexReader,
    snapshot: IndexSnapshot,
    tree: VocabularyTree,
    weighting: WeightingOptions,
    terms: QueryTerms,
    options: SearchOptions,
    timing: dict[str, float],
    executor: Executor | None = None,
    exclude: frozenset[int] = frozenset(),
) -> SearchResult:
    """Rank, filter, verify (and with `options.expand`, expand, rank and verify again) and
    order for a quantised query (`terms`); `timing` holds the stages already run; images of
    pk in `exclude` are never hits."""
    t = time.perf_counter()
    verifying = options.verify is not VerifyMode.NONE
    shortlist = max(options.top_k, options.shortlist if verifying else options.top_k)
    pool = max(shortlist, options.filter_pool) if options.metadata_filter else shortlist
    if terms.own_pk is None:
        words, signatures, indexed = terms.ranking_words, terms.ranking_signatures, ()
    else:  # an indexed image: its words and signatures are its postings'
        words, signatures, indexed = (
            np.zeros(0, np.int32),
            None,
            (IndexedFeatures.every(terms.own_pk, terms.words),),
        )

    def ranked(extra: Sequence[IndexedFeatures] = ()) -> Ranking:
        return rank(
            reader,
            snapshot,
            words,
            pool + len(exclude),
            weighting,
            options.scoring,
            signatures,
            (*indexed, *extra),
        )

    def shortlisted(
        ranking: Ranking,
        known: dict[int, ImageRecord] | None = None,
    ) -> tuple[np.ndarray, np.ndarray, dict[int, ImageRecord]]:
        """The best `shortlist` candidates that pass the filter: pks, scores, and the
        records `known` plus those read of the others."""
        # One read serves the filter, verification (image sizes) and the hits.
        known = known or {}
        records = {
            **known,
            **reader.images_by_pk(
                [pk for pk in ranking.pks.tolist() if pk not in known], live_only=True
            ),
        }
        pks, bow = ranking.pks, ranking.scores
        if exclude or options.metadata_filter:
            keep = np.array(
                [
                    int(pk) not in exclude
                    and int(pk) in records
                    and options.metadata_filter.matches(records[int(pk)].metadata)
                    for pk in pks
                ],
                bool,
            )
            pks, bow = pks[keep][:shortlist], bow[keep][:shortlist]
        return pks, bow, records

    ranking = ranked()
    timing["rank"] = (time.perf_counter() - t) * 1e3
    t = time.perf_counter()
    pks, bow, records = shortlisted(ranking)
    found: dict[int, Verification] = {}
    if verifying:
        found = _verify_shortlist(reader, tree, terms, pks, records, options, executor)
    timing["verify"] = (time.perf_counter() - t) * 1e3

    def inliers_of(candidates: np.ndarray) -> np.ndarray:
        return np.array(
            [found[pk].num_inliers if pk in found else 0 for pk in candidates.tolist()], np.int64
        )

    num_inliers = inliers_of(pks)
    if verifying and options.expand:
        t = time.perf_counter()
        sources = expansion_hits(num_inliers, options.min_inliers, options.expansion.hits)
        if sources.size:
            extra = _expansion_features(
                reader,
                terms,
                [int(pks[i]) for i in sources],
                [found[int(pks[i])].query_from_db for i in sources],
                options.expansion,
            )
            first_pks, first_bow = pks, bow
            pks, bow, records = shortlisted(ranked(extra), records)
            # The expanded shortlist's candidates not verified yet.
            new = np.array(
                [pk for pk in pks[: options.shortlist].tolist() if pk not in found], np.int64
            )
            found.update(_verify_shortlist(reader, tree, terms, new, records, options, executor))
            # Verified hits of the first ranking that the expanded one left out stay hits.
            expanded = set(pks.tolist())
            left_out = np.array(
                [
                    i
                    for i, pk in enumerate(first_pks.tolist())
                    if pk in found
                    and pk not in expanded
                    and found[pk].num_inliers >= options.min_inliers
                ],
                np.int64,
            )
            pks, bow = np.r_[pks, first_pks[left_out]], np.r_[bow, first_bow[left_out]]
            num_inliers = inliers_of(pks)
        timing["expand"] = (time.perf_counter() - t) * 1e3
    transforms = [found[int(pk)].query_from_db if int(pk) in found else None for pk in pks]
    order, score = order_candidates(bow, num_inliers, options.min_inliers)
    hits = [
        _hit(
            records[int(pks[i])],
            float(score[i]),
            float(bow[i]),
            int(num_inliers[i]),
            transforms[i],
            options.min_inliers,
        )
        for i in (order if options.verified_only else order[: options.top_k])
        if int(pks[i]) in records
    ]
    if options.verified_only:  # verified hits come first: the others are dropped
        hits = [h for h in hits if h.verified]
    timing["total"] = sum(v for k, v in timing.items())
    return SearchResult(
        hits[: options.top_k], timing, terms.num_features, terms.width, terms.height
    )


def _verify_shortlist(
    reader: IndexReader,
    tree: VocabularyTree,
    terms: QueryTerms,
    pks: np.ndarray,
    records: dict[int, ImageRecord],
    options: SearchOptions,
    executor: Executor | None,
) -> dict[int, Verification]:
    """Verification of the first `options.shortlist` of the candidates `pks`, by pk."""
    candidates = [int(pk) for pk in pks[: options.shortlist] if int(pk) in records]
    if not candidates:
        return {}
    matches = _tentative_matches(reader, tree, terms, candidates, options)
    return verify_candidates(
        [
            (pk, *matches[pk], (records[pk].width, records[pk].height))
            for pk in candidates
            if pk in matches
        ],
        options,
        terms,
        executor,
    )


def _expansion_features(
    reader: IndexReader,
    terms: QueryTerms,
    pks: list[int],
    transforms: list[np.ndarray],
    options: ExpansionOptions,
) -> list[IndexedFeatures]:
    """The features of the verified hits `pks` that their `transforms` (query_from_db) map
    inside the part of the query searched (`viewfinder.service.search.expansion`)."""
    stored = reader.keypoints(pks)
    out = []
    for pk, transform in zip(pks, transforms):
        if pk not in stored or transform is None or pk == terms.own_pk:
            continue
        geometry, words = stored[pk]
        keep = features_in_view(geometry, transform, terms.view, options.margin)
        if keep.size:
            out.append(IndexedFeatures(pk, words, keep))
    return out


#: A candidate to verify: pk, its keypoints `(M, 4)`, tentative matches `(K, 2)`, `(width, height)`.
Candidate = tuple[int, np.ndarray, np.ndarray, tuple[int, int]]


def verify_candidates(
    candidates: Sequence[Candidate],
    options: SearchOptions,
    query: Features | QueryTerms,
    executor: Executor | None = None,
) -> dict[int, Verification]:
    """Verify candidates, skipping those that cannot reach the top `options.top_k`.

    A candidate's inliers are at most its tentative matches, and a verified hit's score is
    its inliers plus a bag-of-words score below 1. So candidates are verified in waves, most
    matches first, and once `top_k` hits are verified with at least `t` inliers, a candidate
    with `m + 1 < t` matches can only rank below all of them and is left unverified: the
    top `top_k` are exactly those of verifying everything. Results are as verifying each
    candidate on its own, in any order (the verifiers are deterministic).
    """
    ordered = sorted(candidates, key=lambda c: -len(c[2]))
    verified: list[int] = []
    out: dict[int, Verification] = {}

    def one(candidate: Candidate) -> tuple[int, Verification]:
        pk, db_keypoints, pairs, size = candidate
        return pk, verify_matches(
            options.verify.value,
            query.keypoints,
            db_keypoints,
            pairs,
            size,
            options.verification,
            query.scale,
        )

    wave = max(8, 4 * (os.cpu_count() or 1))  # candidates per wave: keeps every thread busy
    for start in range(0, len(ordered), wave):
        batch = ordered[start : start + wave]
        if len(verified) >= options.top_k:
            bar = sorted(verified, reverse=True)[options.top_k - 1]
            batch = [c for c in batch if len(c[2]) + 1 >= bar]
            if not batch:
                break
        for pk, result in executor.map(one, batch) if executor is not None else map(one, batch):
            out[pk] = result
            if result.num_inliers >= options.min_inliers:
                verified.append(result.num_inliers)
    return out


def _hit(
    record: ImageRecord,
    score: float,
    bow: float,
    num_inliers: int,
    transform: np.ndarray | None,
    min_inliers: int,
) -> Hit:
    h = transform if num_inliers >= min_inliers else None
    return Hit(
        record.image_id,
        score,
        bow,
        num_inliers if h is not None else 0,
        h,
        project_outline(h, record.width, record.height) if h is not None else None,
        record.metadata,
        record.width,
        record.height,
        h is not None,
    )


def _tentative_matches(
    reader: IndexReader,
    tree: VocabularyTree,
    terms: QueryTerms,
    pks: list[int],
    options: SearchOptions,
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Per candidate pk: its keypoints `(M, 4)` and the tentative matches `(K, 2)`
    between the query and it, by descriptor codes when the index keeps them (and the
    query has descriptors or codes)."""
    geometry = reader.keypoints(pks)
    code = tree.code
    words = terms.words
    by_codes = (
        options.matching is MatchingMode.DESCRIPTORS
        and code is not None
        and (terms.descriptors is not None or terms.codes is not None)
    )
    codes = reader.descriptor_codes(pks) if by_codes else {}
    out = {
        pk: (
            geometry[pk][0],
            tentative_matches(words, geometry[pk][1], options.verification.matching),
        )
        for pk in pks
        if pk in geometry and pk not in codes
    }
    coded = [pk for pk in pks if pk in geometry and pk in codes]
    if coded and code is not None:
        matching = options.verification.descriptor_matching
        cells = tree.word_cells(matching.cell_level)
        if terms.descriptors is not None:
            query_cells = tree.assign_cells(
                terms.descriptors, words, matching.cell_level, matching.query_cells
            )
            query_codes = code.decode(code.encode(terms.descriptors))
        else:  # an indexed image: its own cells only (multiple assignment needs descriptors)
            query_cells = cells[np.asarray(words)][:, None].astype(np.int32)
            query_codes = code.decode(terms.codes)
        found = match_descriptors(
            query_cells,
            query_codes,
            [(cells[geometry[pk][1]], codes[pk]) for pk in coded],
            matching,
            code.decode,
        )
        out.update({pk: (geometry[pk][0], m) for pk, m in zip(coded, found)})
    return out
