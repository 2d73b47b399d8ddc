"""One shard of a sharded index served from a long-lived process: `ShardServer`, the object
a Dask actor holds on the worker that serves the shard (`shard_cluster`).

It opens the shard's index once, in the worker, and keeps it, with its in-memory snapshot
and vocabulary, for every later call: a query's stages (`IndexView`'s methods, each query in
its own read transaction, opened by `begin` and closed by `end`) and the shard's writes and
reads (`VisualIndex`'s methods). The shard's inverted file is held in memory
(`ResidentPostings`), loaded when the actor starts and caught up at every query. A query's
ranking is in two calls, `start_ranking` and `finish_ranking`, between which the
coordinator sums the shards' populations (`sharded_view`); the votes stay here, and only
the counts the pre-verification vote asks of the shard's best candidates go back
(`KnownCounts`).

Dask runs an actor's calls one at a time on one thread of its worker, so a shard serves
one call at a time. A query whose coordinator never ends it is closed after
`STALE_VIEW_SECONDS`.
"""

from __future__ import annotations

import time
from contextlib import ExitStack
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from viewfinder.indexer.decode import DecodeOptions
from viewfinder.service.search.hamming_scoring import Population
from viewfinder.service.search.index_view import IndexView
from viewfinder.service.search.ranking import PendingRanking, RankingQuery
from viewfinder.service.search.scoring import Ranking, ScoringOptions
from viewfinder.service.search.visual_index import VisualIndex
from viewfinder.storage.database import ensure_database

#: A query left open this long (its coordinator gone) is closed at the next `begin`.
STALE_VIEW_SECONDS = 300.0
#: `VisualIndex` methods and properties a coordinator may call on a shard.
INDEX_CALLS = frozenset(
    {
        "tree",
        "settings",
        "vocabulary_digest",
        "set_vocabulary",
        "add_entry",
        "add_entries",
        "update_metadata",
        "delete",
        "needs_prepare",
        "prepare",
        "collection_counts",
        "live_image_ids",
        "get",
        "page",
        "thumbnail",
        "stats",
        "ping",
    }
)
#: `IndexStore` methods and properties a coordinator may call on a shard's storage.
STORE_CALLS = frozenset(
    {
        "get_meta",
        "set_meta",
        "count_images",
        "size_bytes",
        "describe",
        "backend",
        "live_image_ids",
        "stored_weighting",
    }
)
#: `IndexView` methods a query's stages call on a shard.
VIEW_CALLS = frozenset(
    {
        "records",
        "sizes",
        "image",
        "image_terms",
        "keypoints",
        "explicit",
        "verify",
        "check_edges",
        "pose_peaks",
    }
)


class QueryNotOpen(RuntimeError):
    """A call named a query this shard does not have open (closed as stale, or the shard's
    process restarted since the query began)."""


@dataclass(frozen=True)
class KnownCounts:
    """The weakly consistent match counts of some candidates, `counts[i]` of `pks[i]`
    (`(K,) int64` each), asked back by pk: 0 for a pk not among them."""

    pks: np.ndarray
    counts: np.ndarray

    def counts_of(self, candidates: np.ndarray) -> np.ndarray:
        candidates = np.asarray(candidates, np.int64)
        order = np.argsort(self.pks)
        pks = self.pks[order]
        at = np.minimum(np.searchsorted(pks, candidates), max(pks.size - 1, 0))
        found = (pks.size > 0) & (pks[at] == candidates) if pks.size else np.zeros(0, bool)
        out = np.zeros(candidates.size, np.int64)
        if pks.size:
            out[found] = self.counts[order][at[found]]
        return out


@dataclass
class _OpenQuery:
    started: float
    stack: ExitStack
    view: IndexView
    pending: PendingRanking | None = None


class ShardServer:
    """The index of one shard at `location`, opened in this process (created empty when
    `create` and there is none), and the queries open on it."""

    def __init__(self, location: str, limits: DecodeOptions, create: bool = False) -> None:
        if create:
            ensure_database(location)
            self.index = VisualIndex.create(location, limits, resident_postings=True)
        else:
            self.index = VisualIndex.open(
                location, limits, require_vocabulary=False, resident_postings=True
            )
        if self.index.tree is not None:
            self.index.warm()  # the shard's inverted file into memory now
        self._queries: dict[str, _OpenQuery] = {}

    def call(self, name: str, *args: Any) -> Any:
        """`VisualIndex.<name>(*args)`, or the property `name` when given no arguments."""
        return _invoke(self.index, name, INDEX_CALLS, args)

    def store_call(self, name: str, *args: Any) -> Any:
        """`IndexStore.<name>(*args)` of the shard, or its property `name`."""
        return _invoke(self.index.store, name, STORE_CALLS, args)

    # -- a query's stages ----------------------------------------------------------------
    def begin(self, token: str) -> None:
        """Open query `token`'s read transaction (closing queries left open too long)."""
        now = time.monotonic()
        for stale in [t for t, q in self._queries.items() if now - q.started > STALE_VIEW_SECONDS]:
            self.end(stale)
        stack = ExitStack()
        view = stack.enter_context(self.index.view())
        self._queries[token] = _OpenQuery(now, stack, view)

    def end(self, token: str) -> None:
        """Close query `token` (nothing when it is not open)."""
        query = self._queries.pop(token, None)
        if query is not None:
            query.stack.close()

    def _query(self, token: str) -> _OpenQuery:
        query = self._queries.get(token)
        if query is None:
            raise KeyError(
                f"query {token} is not open on this shard (closed, or its worker restarted)"
            )
        return query

    def view_call(self, token: str, name: str, *args: Any) -> Any:
        """`IndexView.<name>(*args)` in query `token`'s transaction; `verify` and
        `check_edges` run on this shard's own verification threads."""
        if name not in VIEW_CALLS:
            raise ValueError(f"{name} cannot be called on a shard's view")
        view = self._query(token).view
        if name in ("verify", "check_edges"):
            args = (*args[:-1], self.index.verify_executor)
        return getattr(view, name)(*args)

    def start_ranking(self, token: str, query: RankingQuery, options: ScoringOptions) -> Population:
        """Read the postings of `query` and cast its votes; what inter-image burstiness
        counts on this shard."""
        open_query = self._query(token)
        open_query.pending = open_query.view.start_ranking(query, options)
        return open_query.pending.population()

    def finish_ranking(self, token: str, length: int, population: Population) -> Ranking:
        """The shard's `length` best under the collection's `population`, with the weakly
        consistent counts of those candidates (`KnownCounts`) when it has votes."""
        open_query = self._query(token)
        pending = open_query.pending
        if pending is None:
            raise QueryNotOpen(f"query {token} has no ranking started")
        ranking = pending.finish(length, population)
        open_query.pending = None
        if ranking.votes is None:
            return ranking
        return replace(
            ranking, votes=KnownCounts(ranking.pks, ranking.votes.counts_of(ranking.pks))
        )

    def close(self) -> None:
        for token in list(self._queries):
            self.end(token)
        self.index.close()


def _invoke(target: object, name: str, allowed: frozenset[str], args: tuple) -> Any:
    if name not in allowed:
        raise ValueError(f"{name} cannot be called on a shard")
    value = getattr(target, name)
    return value(*args) if callable(value) else value
