"""A sharded index as one `SearchView`: each stage of a `Query` fanned out to the shards
that hold its images, and merged so that the query's result is the one a single index
holding every shard's images would give.

Keys. An image's key is `pk · S + s`: its pk on its shard `s` of `S` (`shard_key`).

Why the merge is exact. Every shard stores one weighting, frozen over the whole
collection (`ShardedIndex.prepare`), so an image's bag-of-words score depends on its own
postings, the query and that weighting only, with one exception: inter-image burstiness
counts, per query feature, the images it votes in over the whole collection. So ranking
runs in two phases: each shard reads its postings and casts its votes, the coordinator sums
the shards' `Population`s, and each shard then scores under that total. Each shard's
`length` best are then a superset of its images among the collection's `length` best, so
merging them by score (ties by key) gives the collection's ranking. Verification is per
image; a shard verifying its candidates skips only those that cannot enter its own top
`top_k`, hence not the collection's. So is an edge check (`check_edges`): each shard reads
the thumbnails and matches of its own candidates and checks them against the query's
edges, found once by the coordinator and sent with the request. The query's other stages
(the vote, the fallback, which candidates the edges check, expansion, the hits) are
`Query`'s own, on the merged lists.

An indexed image's features that join a ranking (an `image_id=` search, query expansion)
are read from their own shard as an explicit query (`IndexView.explicit`) before ranking,
since the other shards lack their postings.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import Executor
from dataclasses import dataclass, replace
from typing import TypeVar

import numpy as np

from viewfinder.indexer.vocabulary import VocabularyTree
from viewfinder.indexer.weighting import WeightingOptions
from viewfinder.service.search.candidates import VerifyPlan
from viewfinder.service.search.chamfer import QueryEdges
from viewfinder.service.search.edge_candidates import EdgePlan
from viewfinder.service.search.edge_verification import EdgeCheck, EdgeRequest
from viewfinder.service.search.hamming_scoring import Population
from viewfinder.service.search.index_view import IndexView, SizedCandidate
from viewfinder.service.search.query_terms import IndexedFeatures, QueryTerms
from viewfinder.service.search.ranking import RankingQuery
from viewfinder.service.search.scoring import Ranking, ScoringOptions
from viewfinder.service.search.verification import Verification
from viewfinder.storage.catalogue import ImageRecord

T = TypeVar("T")
U = TypeVar("U")


class ShardUnavailable(RuntimeError):
    """A shard did not answer (within its deadline, or at all); `shard` is its number."""

    def __init__(self, shard: int, name: str, detail: str) -> None:
        super().__init__(f"shard {name} is unavailable: {detail}")
        self.shard = shard
        self.name = name


def shard_key(pk: int | np.ndarray, shard: int, num_shards: int) -> int | np.ndarray:
    """The key of the image of `pk` on shard `shard` of `num_shards`."""
    return pk * num_shards + shard


def split_keys(keys: Sequence[int], num_shards: int) -> dict[int, list[int]]:
    """`keys` by shard: shard → its pks, in the order of `keys`."""
    out: dict[int, list[int]] = {}
    for key in keys:
        pk, shard = divmod(int(key), num_shards)
        out.setdefault(shard, []).append(pk)
    return out


def joined_query(parts: Sequence[RankingQuery]) -> RankingQuery:
    """The explicit queries `parts` (no indexed features) as one, in order: signatures or
    geometry None when a part with words lacks them."""
    parts = [p for p in parts if np.size(p.words)]
    if not parts:
        return RankingQuery(np.zeros(0, np.int32))

    def values(field: str) -> np.ndarray | None:
        found = [getattr(p, field) for p in parts]
        return None if any(v is None for v in found) else np.concatenate(found)

    words = np.concatenate([np.asarray(p.words, np.int32) for p in parts])
    return RankingQuery(words, values("signatures"), (), values("geometry"))


def merge_rankings(rankings: Sequence[Ranking], length: int) -> Ranking:
    """The `length` best of the shards' rankings (`rankings[s]` of shard `s`, by pk), by
    score then key; their vote counts kept per shard (`ShardVotes`)."""
    num_shards = len(rankings)
    keys = np.concatenate(
        [shard_key(r.pks.astype(np.int64), s, num_shards) for s, r in enumerate(rankings)]
    )
    scores = np.concatenate([r.scores for r in rankings])
    order = np.lexsort((keys, -scores))[:length]
    votes = None
    if any(r.votes is not None for r in rankings):
        votes = ShardVotes(tuple(r.votes for r in rankings))
    return Ranking(keys[order], scores[order], sum(r.num_postings for r in rankings), votes)


@dataclass(frozen=True)
class ShardVotes:
    """The weakly consistent votes of a merged ranking: each shard's own, asked by key."""

    shards: tuple

    def counts_of(self, keys: np.ndarray) -> np.ndarray:
        """`(K,) int64` weakly consistent match counts of the images `keys`."""
        keys = np.asarray(keys, np.int64)
        out = np.zeros(keys.size, np.int64)
        num_shards = len(self.shards)
        for shard, votes in enumerate(self.shards):
            mine = np.flatnonzero(keys % num_shards == shard)
            if mine.size and votes is not None:
                out[mine] = votes.counts_of(keys[mine] // num_shards)
        return out


class ShardedView:
    """One consistent state of every shard (each an `IndexView`, or a remote shard's view
    of the same methods, with its own read transaction) as one `SearchView`, of the
    shards' vocabulary `tree` and `weighting`. `fan_out`,
    when given, runs a stage on every shard in parallel (`Executor.map`); `locate`, when
    given, names the shard of an image id.

    A shard that raises `ShardUnavailable` is left out of the rest of the query and named
    in `missing`: the answer is then the other shards' (partial)."""

    def __init__(
        self,
        views: Sequence[IndexView],
        tree: VocabularyTree,
        weighting: WeightingOptions,
        fan_out: Executor | None = None,
        locate: Callable[[str], int] | None = None,
    ) -> None:
        if not views:
            raise ValueError("a sharded view needs at least one shard")
        self.views = tuple(views)
        self.tree = tree  # the shards' one vocabulary
        self.weighting = weighting
        self.fan_out = fan_out
        self.locate = locate  # the shard of an image id (every shard is asked without it)
        self.missing: set[int] = set()

    def _on_shards(self, shards: Sequence[int], fn: Callable[[int], T]) -> dict[int, T]:
        """`fn(shard)` on each of `shards` that is not missing, in parallel; those that
        raise `ShardUnavailable` become missing."""
        live = [s for s in shards if s not in self.missing]

        def guarded(shard: int) -> tuple[int, T | None, bool]:
            try:
                return shard, fn(shard), True
            except ShardUnavailable:
                return shard, None, False

        out: dict[int, T] = {}
        for shard, value, answered in self._map(guarded, live):
            if answered:
                out[shard] = value  # type: ignore[assignment]
            else:
                self.missing.add(shard)
        return out

    def _map(self, fn: Callable[[T], U], items: Sequence[T]) -> list[U]:
        if self.fan_out is None or len(items) < 2:
            return [fn(item) for item in items]
        return list(self.fan_out.map(fn, items))

    def _on_keys(
        self, keys: Sequence[int], fn: Callable[[int, list[int]], dict[int, T]]
    ) -> dict[int, T]:
        """`fn(shard, pks)` on each shard holding some of `keys` (`fn` returns by pk),
        merged by key."""
        num_shards = len(self.views)
        by_shard = split_keys(keys, num_shards)
        found = self._on_shards(list(by_shard), lambda shard: fn(shard, by_shard[shard]))
        out: dict[int, T] = {}
        for shard, part in found.items():
            out.update({int(shard_key(pk, shard, num_shards)): v for pk, v in part.items()})
        return out

    def _explicit(self, query: RankingQuery) -> RankingQuery:
        """`query` with its indexed features read from their shards as explicit terms."""
        if not query.indexed:
            return query
        num_shards = len(self.views)

        def explicit(features: IndexedFeatures) -> RankingQuery | None:
            pk, shard = divmod(int(features.pk), num_shards)
            part = self._on_shards(
                [shard], lambda s: self.views[s].explicit(replace(features, pk=pk))
            )
            return part.get(shard)  # None when its shard is missing

        found = self._map(explicit, list(query.indexed))
        own = RankingQuery(query.words, query.signatures, (), query.geometry)
        return joined_query([own, *(part for part in found if part is not None)])

    def rank(self, query: RankingQuery, length: int, options: ScoringOptions) -> Ranking:
        query = self._explicit(query)
        every = range(len(self.views))
        pending = self._on_shards(every, lambda s: self.views[s].start_ranking(query, options))
        population = Population.summed([p.population() for p in pending.values()])
        finished = self._on_shards(list(pending), lambda s: pending[s].finish(length, population))
        rankings = [finished.get(s, Ranking.empty()) for s in every]
        return merge_rankings(rankings, length)

    def records(self, keys: Sequence[int]) -> dict[int, ImageRecord]:
        num_shards = len(self.views)

        def read(shard: int, pks: list[int]) -> dict[int, ImageRecord]:
            return {
                pk: replace(r, pk=int(shard_key(pk, shard, num_shards)))
                for pk, r in self.views[shard].records(pks).items()
            }

        return self._on_keys(keys, read)

    def sizes(self, keys: Sequence[int]) -> dict[int, tuple[int, int]]:
        return self._on_keys(keys, lambda shard, pks: self.views[shard].sizes(pks))

    def image(self, image_id: str) -> ImageRecord | None:
        shards = range(len(self.views)) if self.locate is None else [self.locate(image_id)]
        found = self._on_shards(shards, lambda s: self.views[s].image(image_id))
        for shard, record in sorted(found.items()):
            if record is not None:
                return replace(record, pk=int(shard_key(record.pk, shard, len(self.views))))
        return None

    def image_terms(self, record: ImageRecord, max_side: int) -> QueryTerms | None:
        pk, shard = divmod(record.pk, len(self.views))
        found = self._on_shards(
            [shard], lambda s: self.views[s].image_terms(replace(record, pk=pk), max_side)
        )
        terms = found.get(shard)
        return None if terms is None else replace(terms, own_pk=record.pk)

    def keypoints(self, keys: Sequence[int]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        return self._on_keys(keys, lambda shard, pks: self.views[shard].keypoints(pks))

    def verify(
        self,
        terms: QueryTerms,
        candidates: Sequence[SizedCandidate],
        by_codes: bool,
        plan: VerifyPlan,
        executor: Executor | None,
    ) -> dict[int, Verification]:
        num_shards = len(self.views)
        sizes = dict(candidates)

        def run(shard: int, pks: list[int]) -> dict[int, Verification]:
            sized = [(pk, sizes[int(shard_key(pk, shard, num_shards))]) for pk in pks]
            return self.views[shard].verify(terms, sized, by_codes, plan, executor)

        return self._on_keys(list(sizes), run)

    def check_edges(
        self,
        terms: QueryTerms,
        edges: QueryEdges,
        requests: Sequence[EdgeRequest],
        by_codes: bool,
        plan: EdgePlan,
        executor: Executor | None,
    ) -> dict[int, EdgeCheck]:
        num_shards = len(self.views)
        by_key = {r.pk: r for r in requests}

        def run(shard: int, pks: list[int]) -> dict[int, EdgeCheck]:
            mine = [replace(by_key[int(shard_key(pk, shard, num_shards))], pk=pk) for pk in pks]
            return self.views[shard].check_edges(terms, edges, mine, by_codes, plan, executor)

        return self._on_keys(list(by_key), run)

    def pose_peaks(
        self,
        terms: QueryTerms,
        candidates: Sequence[SizedCandidate],
        by_codes: bool,
        plan: EdgePlan,
    ) -> dict[int, int]:
        num_shards = len(self.views)
        sizes = dict(candidates)

        def run(shard: int, pks: list[int]) -> dict[int, int]:
            sized = [(pk, sizes[int(shard_key(pk, shard, num_shards))]) for pk in pks]
            return self.views[shard].pose_peaks(terms, sized, by_codes, plan)

        return self._on_keys(list(sizes), run)
