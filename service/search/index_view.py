"""What a query reads of an index, as one object: `SearchView`, the reads and the work a
`viewfinder.service.search.query.Query` asks of the images it searches (ranking them,
their records, keypoints and the verification of candidates), and `IndexView`, the view of
one index in one consistent state.

A sharded index (`viewfinder.service.search.sharded_view`) is another `SearchView`: the
same `Query` runs over it, its stages fanned out to the shards and merged.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from concurrent.futures import Executor
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from viewfinder.indexer.vocabulary import VocabularyTree
from viewfinder.indexer.weighting import WeightingOptions
from viewfinder.service.search.candidates import (
    Candidate,
    VerifyPlan,
    candidate_matches,
    matches_by_codes,
    query_side,
    verify_candidates,
)
from viewfinder.service.search.chamfer import QueryEdges
from viewfinder.service.search.edge_candidates import (
    EdgePlan,
    compact_matches,
    edge_checks,
    known_matches,
    pose_peaks,
)
from viewfinder.service.search.edge_verification import EdgeCheck, EdgeRequest
from viewfinder.service.search.query_terms import IndexedFeatures, QueryTerms, indexed_image_terms
from viewfinder.service.search.ranking import (
    PendingRanking,
    RankingQuery,
    explicit_query,
    start_ranking,
)
from viewfinder.service.search.scoring import Ranking, ScoringOptions
from viewfinder.service.search.snapshot import IndexSnapshot
from viewfinder.service.search.verification import Verification
from viewfinder.storage.catalogue import ImageRecord
from viewfinder.storage.index_store import IndexReader
from viewfinder.storage.inverted_file import Postings

#: A candidate to verify: its pk and its `(width, height)` px.
SizedCandidate = tuple[int, tuple[int, int]]


class SearchView(Protocol):
    """The images a query searches, in one consistent state. Images are named by integer
    keys (an index's pks; a sharded view's keys name the shard too), and every method takes
    and returns keys."""

    @property
    def tree(self) -> VocabularyTree: ...
    @property
    def weighting(self) -> WeightingOptions: ...

    def rank(self, query: RankingQuery, length: int, options: ScoringOptions) -> Ranking:
        """The `length` best images for `query`, best first, ties by key."""

    def records(self, keys: Sequence[int]) -> dict[int, ImageRecord]:
        """The records of the live images among `keys`, by key (`ImageRecord.pk` is the
        key)."""

    def sizes(self, keys: Sequence[int]) -> dict[int, tuple[int, int]]:
        """`(width, height)` px of the live images among `keys`, by key."""

    def image(self, image_id: str) -> ImageRecord | None:
        """The record of the live image `image_id` (its `pk` is its key), None if absent."""

    def image_terms(self, record: ImageRecord, max_side: int) -> QueryTerms | None:
        """The query terms of the indexed image of `record` (see `indexed_image_terms`)."""

    def keypoints(self, keys: Sequence[int]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """Per key: the image's keypoints `(M, 4) float32` and words `(M,) int32`."""

    def verify(
        self,
        terms: QueryTerms,
        candidates: Sequence[SizedCandidate],
        by_codes: bool,
        plan: VerifyPlan,
        executor: Executor | None,
    ) -> dict[int, Verification]:
        """The candidates' verifications by key, those that cannot reach the top
        `plan.top_k` possibly left out (`verify_candidates`)."""

    def check_edges(
        self,
        terms: QueryTerms,
        edges: QueryEdges,
        requests: Sequence[EdgeRequest],
        by_codes: bool,
        plan: EdgePlan,
        executor: Executor | None,
    ) -> dict[int, EdgeCheck]:
        """The edge check of each request, by key (`edge_candidates.edge_checks`)."""

    def pose_peaks(
        self,
        terms: QueryTerms,
        candidates: Sequence[SizedCandidate],
        by_codes: bool,
        plan: EdgePlan,
    ) -> dict[int, int]:
        """The matches in the fullest pose bin of each candidate, by key
        (`edge_candidates.pose_peaks`)."""


class PostingSource(Protocol):
    """Where a ranking reads postings: the index's own reader (SQL), or the inverted file
    held in memory (`viewfinder.storage.resident_postings.ResidentPostings`) of the same
    state; both give the same arrays."""

    def read_postings(self, words: np.ndarray) -> Postings: ...


@dataclass(frozen=True)
class IndexView:
    """One consistent state of an index as a query reads it: a read transaction, the
    scoring `snapshot` of the state it sees, the vocabulary `tree` and the `weighting`;
    `postings`, when given, the inverted file of that state held in memory, which rankings
    read instead of the database. Keys are the index's pks."""

    reader: IndexReader
    snapshot: IndexSnapshot
    tree: VocabularyTree
    weighting: WeightingOptions
    postings: PostingSource | None = None
    # The tentative matches verification formed, by pk, for an edge check to reuse: the
    # matched keypoints of each candidate `(K, 4)` and its matches `(K, 2)` into them (the
    # view lives for one query, so these are that query's).
    matched: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)

    @property
    def source(self) -> PostingSource:
        """What rankings read postings from."""
        return self.postings if self.postings is not None else self.reader

    def rank(self, query: RankingQuery, length: int, options: ScoringOptions) -> Ranking:
        return self.start_ranking(query, options).finish(length)

    def start_ranking(self, query: RankingQuery, options: ScoringOptions) -> PendingRanking:
        """The ranking of `query` with its postings read and its votes cast
        (`ranking.start_ranking`)."""
        return start_ranking(self.source, self.snapshot, query, self.weighting, options)

    def explicit(self, features: IndexedFeatures) -> RankingQuery:
        """The kept features of one of this index's images as a query of their own
        (`ranking.explicit_query`)."""
        return explicit_query(self.source, self.snapshot, features)

    def records(self, keys: Sequence[int]) -> dict[int, ImageRecord]:
        return self.reader.images_by_pk(list(keys), live_only=True)

    def sizes(self, keys: Sequence[int]) -> dict[int, tuple[int, int]]:
        return self.reader.image_sizes(list(keys))

    def image(self, image_id: str) -> ImageRecord | None:
        return self.reader.get_image(image_id)

    def image_terms(self, record: ImageRecord, max_side: int) -> QueryTerms | None:
        return indexed_image_terms(self.reader, record.pk, record, max_side)

    def keypoints(self, keys: Sequence[int]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        return self.reader.keypoints(list(keys))

    def verify(
        self,
        terms: QueryTerms,
        candidates: Sequence[SizedCandidate],
        by_codes: bool,
        plan: VerifyPlan,
        executor: Executor | None,
    ) -> dict[int, Verification]:
        sizes = dict(candidates)
        pks = list(sizes)
        side = None
        if matches_by_codes(self.tree, terms, by_codes):  # the query's side once, not per chunk
            side = query_side(self.tree, terms, plan.options.descriptor_matching)

        def matched() -> Iterator[list[Candidate]]:
            # Each chunk matched when `verify_candidates` asks for it: while the threads fit
            # the chunk before.
            size = plan.options.chunk
            for start in range(0, len(pks), size):
                chunk = pks[start : start + size]
                found = candidate_matches(
                    self.reader, self.tree, terms, chunk, by_codes, plan.options, side
                )
                self.matched.update({pk: compact_matches(*m) for pk, m in found.items()})
                yield [Candidate(pk, *found[pk], sizes[pk]) for pk in chunk if pk in found]

        return verify_candidates(matched(), plan, terms, executor)

    def check_edges(
        self,
        terms: QueryTerms,
        edges: QueryEdges,
        requests: Sequence[EdgeRequest],
        by_codes: bool,
        plan: EdgePlan,
        executor: Executor | None,
    ) -> dict[int, EdgeCheck]:
        return edge_checks(
            self.reader, self.tree, terms, edges, requests, by_codes, plan, executor, self.matched
        )

    def pose_peaks(
        self,
        terms: QueryTerms,
        candidates: Sequence[SizedCandidate],
        by_codes: bool,
        plan: EdgePlan,
    ) -> dict[int, int]:
        sizes = dict(candidates)
        matches = known_matches(
            self.reader, self.tree, terms, list(sizes), by_codes, plan, self.matched
        )
        self.matched.update(
            {pk: compact_matches(*m) for pk, m in matches.items() if pk not in self.matched}
        )
        return pose_peaks(terms, matches, sizes, plan)
