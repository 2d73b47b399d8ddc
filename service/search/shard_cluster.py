"""The shards of a sharded index served by Dask actors: each shard's `ShardServer` lives on
one worker of a Dask distributed cluster (a `LocalCluster` of this machine for `local:N`,
or the scheduler at `tcp://host:8786`), and `RemoteShard` is its proxy here, with the
methods of `VisualIndex` that `ShardedIndex` calls.

Every call waits at most `deadline` seconds. A shard that does not answer in time, or whose
worker is gone, raises `ShardUnavailable`: a search leaves it out (and says so), a write to
it fails before anything is written there. The next call after a failure places a new
actor (on any worker, the restarted one included) and opens the shard's index again from
its database, where every acknowledged write is: nothing is kept only in a worker's memory.

On a remote cluster every worker must reach the shards' locations (PostgreSQL URLs, or
SQLite paths on a shared filesystem). Importing this module imports Dask.
"""

from __future__ import annotations

import threading
import uuid
from collections.abc import Iterator, Sequence
from contextlib import ExitStack, contextmanager
from typing import Any

import dask

from viewfinder.indexer.cluster import connect, parse_cluster, serving_settings
from viewfinder.indexer.decode import DecodeOptions
from viewfinder.indexer.indexing import IndexSettings
from viewfinder.indexer.vocabulary import VocabularyTree
from viewfinder.service.search.candidates import VerifyPlan
from viewfinder.service.search.chamfer import QueryEdges
from viewfinder.service.search.edge_candidates import EdgePlan
from viewfinder.service.search.edge_verification import EdgeCheck, EdgeRequest
from viewfinder.service.search.hamming_scoring import Population
from viewfinder.service.search.index_view import SizedCandidate
from viewfinder.service.search.query_terms import IndexedFeatures, QueryTerms
from viewfinder.service.search.ranking import RankingQuery
from viewfinder.service.search.scoring import Ranking, ScoringOptions
from viewfinder.service.search.shard_server import QueryNotOpen, ShardServer
from viewfinder.service.search.sharded_view import ShardUnavailable
from viewfinder.service.search.verification import Verification
from viewfinder.storage.catalogue import ImageRecord
from viewfinder.storage.shard_layout import Shard

#: Seconds a shard has to answer one call, by default.
DEFAULT_DEADLINE = 30.0
#: Seconds placing a shard's actor (opening its index) may take.
PLACEMENT_SECONDS = 120.0


class RemoteShard:
    """Shard number `number` (`shard`) served by a `ShardServer` actor through `client`."""

    def __init__(
        self,
        client: Any,
        number: int,
        shard: Shard,
        limits: DecodeOptions,
        deadline: float = DEFAULT_DEADLINE,
        create: bool = False,
    ) -> None:
        self.client = client
        self.number = number
        self.shard = shard
        self.limits = limits
        self.deadline = deadline
        self._create = create
        self._actor: Any = None
        self._lock = threading.Lock()
        self.store = RemoteStore(self)
        self._cached: dict[str, Any] = {}

    @property
    def name(self) -> str:
        return self.shard.name

    def _place(self) -> Any:
        """The shard's actor, placed (again) when there is none."""
        with self._lock:
            if self._actor is None:
                future = self.client.submit(
                    ShardServer,
                    self.shard.location,
                    self.limits,
                    self._create,
                    actor=True,
                    key=f"shard-{self.number}-{uuid.uuid4().hex}",
                )
                self._actor = future.result(timeout=PLACEMENT_SECONDS)
                self._cached.clear()
            return self._actor

    def invoke(self, method: str, *args: Any) -> Any:
        """`ShardServer.<method>(*args)` on the shard's actor, within the deadline. The
        shard's own errors (a bad metadata value, a full disk) are raised as they are;
        a shard that cannot answer raises `ShardUnavailable`."""
        try:
            actor = self._place()
            return getattr(actor, method)(*args).result(timeout=self.deadline)
        except Exception as exc:
            if not self._unreachable(exc):
                raise
            with self._lock:
                self._actor = None  # placed again at the next call
            detail = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
            raise ShardUnavailable(self.number, self.name, detail) from None

    def _unreachable(self, exc: Exception) -> bool:
        """Whether `exc` says the shard's actor cannot answer (its worker lost or too slow,
        or the actor unknown to a restarted worker), as opposed to an error of the call."""
        from concurrent.futures import CancelledError

        if isinstance(exc, (TimeoutError, OSError, CancelledError, QueryNotOpen)):
            return True  # OSError: Dask's comm errors (CommClosedError) among them
        if isinstance(exc, RuntimeError) and "Actor was lost" in str(exc):
            return True
        actor = self._actor
        return isinstance(exc, KeyError) and actor is not None and exc.args == (actor.key,)

    def _call(self, name: str, *args: Any) -> Any:
        return self.invoke("call", name, *args)

    def _property(self, name: str) -> Any:
        if name not in self._cached:
            self._cached[name] = self._call(name)
        return self._cached[name]

    # -- what the index records ----------------------------------------------------------
    @property
    def tree(self) -> VocabularyTree | None:
        return self._property("tree")

    @property
    def settings(self) -> IndexSettings:
        return self._property("settings")

    @property
    def vocabulary_digest(self) -> str | None:
        return self._property("vocabulary_digest")

    @property
    def verify_executor(self) -> None:
        return None  # verification runs on the shard

    def set_vocabulary(self, tree: VocabularyTree, settings: IndexSettings) -> None:
        self._call("set_vocabulary", tree, settings)
        self._cached.clear()

    # -- writes and reads ----------------------------------------------------------------
    def __getattr__(self, name: str) -> Any:
        """The shard's other `VisualIndex` methods (`shard_server.INDEX_CALLS`)."""
        from viewfinder.service.search.shard_server import INDEX_CALLS

        if name.startswith("_") or name not in INDEX_CALLS:
            raise AttributeError(name)
        return lambda *args: self._call(name, *args)

    @contextmanager
    def view(self) -> Iterator[RemoteShardView]:
        """One query's read transaction on the shard."""
        token = uuid.uuid4().hex
        self.invoke("begin", token)
        try:
            yield RemoteShardView(self, token)
        finally:
            try:
                self.invoke("end", token)
            except ShardUnavailable:
                pass  # the shard closes it when it is back (or it went with its worker)

    def close(self) -> None:
        with self._lock:
            if self._actor is not None:
                try:
                    self._actor.close().result(timeout=self.deadline)
                except Exception:  # noqa: BLE001 — a shard gone is closed already
                    pass
                self._actor = None


class RemoteStore:
    """The storage calls of a remote shard (`shard_server.STORE_CALLS`)."""

    def __init__(self, shard: RemoteShard) -> None:
        self._shard = shard

    @property
    def backend(self) -> str:
        return self._shard.invoke("store_call", "backend")

    def __getattr__(self, name: str) -> Any:
        from viewfinder.service.search.shard_server import STORE_CALLS

        if name.startswith("_") or name not in STORE_CALLS:
            raise AttributeError(name)
        return lambda *args: self._shard.invoke("store_call", name, *args)


class _RemotePending:
    """A ranking started on a remote shard: its population, and its `finish` there."""

    def __init__(self, view: RemoteShardView, population: Population) -> None:
        self._view = view
        self._population = population

    def population(self) -> Population:
        return self._population

    def finish(self, shortlist: int, population: Population | None = None) -> Ranking:
        return self._view.shard.invoke(
            "finish_ranking", self._view.token, shortlist, population or self._population
        )


class RemoteShardView:
    """One query's view of a remote shard, with `IndexView`'s methods."""

    def __init__(self, shard: RemoteShard, token: str) -> None:
        self.shard = shard
        self.token = token

    def _call(self, name: str, *args: Any) -> Any:
        return self.shard.invoke("view_call", self.token, name, *args)

    def start_ranking(self, query: RankingQuery, options: ScoringOptions) -> _RemotePending:
        population = self.shard.invoke("start_ranking", self.token, query, options)
        return _RemotePending(self, population)

    def explicit(self, features: IndexedFeatures) -> RankingQuery:
        return self._call("explicit", features)

    def records(self, keys: Sequence[int]) -> dict[int, ImageRecord]:
        return self._call("records", list(keys))

    def sizes(self, keys: Sequence[int]) -> dict[int, tuple[int, int]]:
        return self._call("sizes", list(keys))

    def image(self, image_id: str) -> ImageRecord | None:
        return self._call("image", image_id)

    def image_terms(self, record: ImageRecord, max_side: int) -> QueryTerms | None:
        return self._call("image_terms", record, max_side)

    def keypoints(self, keys: Sequence[int]) -> dict:
        return self._call("keypoints", list(keys))

    def verify(
        self,
        terms: QueryTerms,
        candidates: Sequence[SizedCandidate],
        by_codes: bool,
        plan: VerifyPlan,
        executor: object = None,
    ) -> dict[int, Verification]:
        return self._call("verify", terms, list(candidates), by_codes, plan, None)

    def check_edges(
        self,
        terms: QueryTerms,
        edges: QueryEdges,
        requests: Sequence[EdgeRequest],
        by_codes: bool,
        plan: EdgePlan,
        executor: object = None,
    ) -> dict[int, EdgeCheck]:
        return self._call("check_edges", terms, edges, list(requests), by_codes, plan, None)

    def pose_peaks(
        self,
        terms: QueryTerms,
        candidates: Sequence[SizedCandidate],
        by_codes: bool,
        plan: EdgePlan,
    ) -> dict[int, int]:
        return self._call("pose_peaks", terms, list(candidates), by_codes, plan)


class ShardCluster:
    """A Dask client for a sharded index's actors: `spec` is `local:N` (a `LocalCluster` of
    N one-thread workers started here and stopped on `close`) or a scheduler address."""

    def __init__(self, spec: str) -> None:
        address, workers = parse_cluster(spec)
        self._stack = ExitStack()
        try:
            with dask.config.set(serving_settings()):
                self.client = connect(address, workers, self._stack)
        except BaseException:
            self._stack.close()
            raise

    def shards(
        self,
        shards: Sequence[Shard],
        limits: DecodeOptions,
        deadline: float = DEFAULT_DEADLINE,
        create: bool = False,
    ) -> list[RemoteShard]:
        """A proxy for each shard, its actor placed now."""
        out = [
            RemoteShard(self.client, i, shard, limits, deadline, create)
            for i, shard in enumerate(shards)
        ]
        for shard in out:
            shard.invoke("call", "ping")
        return out

    def close(self) -> None:
        self._stack.close()
