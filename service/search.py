"""The query pipeline: features → words → tf-idf shortlist → spatial verification → hits.

`Searcher` follows the lifecycle of a visual index: it is opened on a prepared index,
keeps the small per-image arrays in memory (refreshed when the index changes) and
answers queries; everything heavy stays in the index.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from indexer.features import FeatureOptions, Features, extract_features
from indexer.indexing import load_tree, stored_feature_options
from indexer.vocabulary import VocabularyTree
from indexer.weighting import WeightingOptions
from service.scoring import ImageTable, ScoringOptions, rank
from service.descriptor_matching import match_descriptors
from service.matching import tentative_matches
from service.verification import VerificationOptions, project_outline, verify_matches
from storage.index_store import IndexStore, IndexStoreError

#: Values accepted for `SearchOptions.verify`.
VERIFY_MODES = ("none", "ransac", "hough")
#: Values accepted for `SearchOptions.matching`.
MATCHING_MODES = ("descriptors", "words")


@dataclass(frozen=True)
class SearchOptions:
    """Per-query settings."""

    top_k: int = 10  # hits returned
    shortlist: int = 100  # bag-of-words candidates passed to spatial verification
    verify: str = "ransac"  # 'none', 'ransac' or 'hough'
    min_inliers: int = 12  # a verified hit needs at least this many inliers
    # Tentative matches for verification: nearest-neighbour 'descriptors' (needs an index
    # with descriptor codes; otherwise 'words' is used) or shared visual 'words'.
    matching: str = "descriptors"
    scoring: ScoringOptions = ScoringOptions()  # tf-idf ranking
    verification: VerificationOptions = field(default_factory=VerificationOptions)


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


@dataclass(frozen=True)
class SearchResult:
    hits: list[Hit]
    timing_ms: dict[str, float]  # decode_extract, quantize, rank, verify, total
    num_query_features: int
    query_width: int  # px, EXIF orientation applied
    query_height: int


def order_candidates(bow_scores: np.ndarray, num_inliers: np.ndarray, min_inliers: int) -> tuple[np.ndarray, np.ndarray]:
    """Re-rank by inliers (Philbin et al., CVPR 2007, §5): images with at least
    `min_inliers` come first by inlier count, the rest keep their bag-of-words order.

    `(K,)` arrays in bag-of-words order → `(order (K,) int64, score (K,) float64)` where
    `score = inliers + bow` for verified images and `bow` (≤ 1) otherwise.
    """
    verified = num_inliers >= min_inliers
    score = np.where(verified, num_inliers + bow_scores, bow_scores)
    order = np.lexsort((np.arange(score.size), -score))
    return order, score


class Searcher:
    """Answers queries against one index."""

    def __init__(self, store: IndexStore, feature_options: FeatureOptions = FeatureOptions()) -> None:
        """`feature_options` only supplies decoding limits when the index records the
        extraction settings its images were built with (it always does once built)."""
        tree = load_tree(store)
        if tree is None:
            raise IndexStoreError("the index has no vocabulary: build it first")
        self.store = store
        self.tree: VocabularyTree = tree
        self.feature_options = stored_feature_options(store, feature_options)
        self.weighting = WeightingOptions.from_json(store.get_meta("weighting"))
        self.table = ImageTable(store)
        self.table.refresh()

    def search(self, data: bytes, options: SearchOptions = SearchOptions(),
               roi: tuple[float, float, float, float] | None = None) -> SearchResult:
        """Search with image bytes; raises `ImageDecodeError` for bad bytes."""
        start = time.perf_counter()
        features = extract_features(data, self.feature_options)
        extract_ms = (time.perf_counter() - start) * 1e3
        return self.search_features(features, options, roi, extract_ms)

    def search_features(self, features: Features, options: SearchOptions = SearchOptions(),
                        roi: tuple[float, float, float, float] | None = None,
                        extract_ms: float = 0.0) -> SearchResult:
        if options.verify not in VERIFY_MODES:
            raise ValueError(f"unknown verification {options.verify!r}; expected one of {VERIFY_MODES}")
        if options.matching not in MATCHING_MODES:
            raise ValueError(f"unknown matching {options.matching!r}; expected one of {MATCHING_MODES}")
        if roi is not None:
            features = features.within(roi)
        timing = {"decode_extract": extract_ms}
        t = time.perf_counter()
        words = self.tree.quantize(features.descriptors)
        timing["quantize"] = (time.perf_counter() - t) * 1e3
        t = time.perf_counter()
        shortlist = max(options.top_k, options.shortlist if options.verify != "none" else options.top_k)
        ranking = rank(self.store, self.table, words, shortlist, self.weighting, options.scoring)
        timing["rank"] = (time.perf_counter() - t) * 1e3
        t = time.perf_counter()
        pks, bow = ranking.pks, ranking.scores
        # One read serves verification (image sizes) and the hits; an image deleted while
        # this query runs is neither verified nor returned.
        records = self.store.images_by_pk(pks.tolist(), live_only=True)
        num_inliers = np.zeros(pks.size, np.int64)
        transforms: list[np.ndarray | None] = [None] * pks.size
        if options.verify != "none" and pks.size:
            verification = replace(options.verification, min_inliers=options.min_inliers)
            candidates = [int(pk) for pk in pks[: options.shortlist] if int(pk) in records]
            matches = self._tentative_matches(features, words, candidates, options)
            for i, pk in enumerate(pks[: options.shortlist]):
                record = records.get(int(pk))
                if record is None or int(pk) not in matches:
                    continue
                db_kp, pair = matches[int(pk)]
                result = verify_matches(options.verify, features.keypoints, db_kp, pair,
                                        (record.width, record.height), verification)
                num_inliers[i], transforms[i] = result.num_inliers, result.query_from_db
        timing["verify"] = (time.perf_counter() - t) * 1e3
        order, score = order_candidates(bow, num_inliers, options.min_inliers)
        order = order[: options.top_k]
        hits = []
        for i in order:
            record = records.get(int(pks[i]))
            if record is None:  # deleted while this query ran
                continue
            h = transforms[i] if num_inliers[i] >= options.min_inliers else None
            hits.append(Hit(record.image_id, float(score[i]), float(bow[i]),
                            int(num_inliers[i]) if h is not None else 0, h,
                            project_outline(h, record.width, record.height) if h is not None else None,
                            record.metadata, record.width, record.height))
        timing["total"] = extract_ms + sum(v for k, v in timing.items() if k != "decode_extract")
        return SearchResult(hits, timing, features.num_features, features.width, features.height)

    def _tentative_matches(self, features: Features, words: np.ndarray, pks: list[int],
                           options: SearchOptions) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """Per candidate pk: its keypoints `(M, 4)` and the tentative matches `(K, 2)`
        between the query and it, by descriptor codes when the index keeps them."""
        geometry = self.store.keypoints(pks)
        code = self.tree.code
        codes = self.store.descriptor_codes(pks) if options.matching == "descriptors" and code is not None else {}
        by_words = [pk for pk in pks if pk in geometry and pk not in codes]
        out = {pk: (geometry[pk][0], tentative_matches(words, geometry[pk][1],
                                                       options.verification.matching))
               for pk in by_words}
        coded = [pk for pk in pks if pk in geometry and pk in codes]
        if coded and code is not None:
            matching = options.verification.descriptor_matching
            cells = self.tree.word_cells(matching.cell_level)
            query_cells = self.tree.assign_cells(features.descriptors, words, matching.cell_level,
                                                 matching.query_cells)
            found = match_descriptors(query_cells, code.encode(features.descriptors),
                                      [(cells[geometry[pk][1]], codes[pk]) for pk in coded], matching)
            out.update({pk: (geometry[pk][0], m) for pk, m in zip(coded, found)})
        return out
