"""Sharded ranking latency on a synthetic collection held in memory (`viewfinder bench
shards`): the two-phase ranking of `sharded_view`, over shards served by Dask actors.

The collection and its queries are `bench ranking --in-memory`'s (`synthetic_postings`):
its word laws, query draws, signature centres and noise, idf and posting cap
(`within_budget`, over all `num_images`). A query feature's signature is its word's
centre.

Shards. `num_shards` actors (`SyntheticShard`), one on each worker of a `LocalCluster` of
one-thread worker processes (one shard is an actor too: one and several shards are
measured alike). Shard `s` of `S` holds the contiguous pks `[s·N // S, (s+1)·N // S)`.
The coordinator calls the actors directly (not through the scheduler), both phases of a
query in one coroutine on its client's event loop (`ShardFleet`). The workers keep glibc's
allocator settings unless `dask_malloc_trim` (Dask's nannies set `MALLOC_TRIM_THRESHOLD_`).

Not timed, per query: the coordinator draws the query and sends every shard its seed;
each shard draws its own postings of the query's words (their union over the shards is
exactly what one shard holding every image draws) and keeps them in compact form
(`CompactPostings`). No angle and scale codes: weak geometric consistency is off, as in
`bench ranking --in-memory` without `--wgc`.

Timed, per query, at the coordinator: every shard in parallel decodes its rows (the
`unpack_pks` and gathers of a resident read), casts its Hamming votes (`HammingPass`) and
returns its `Population`; the coordinator sums them; every shard scores under that sum and
returns its `shortlist` best (`PendingRanking.finish`); the coordinator merges them
(`merge_rankings`). Each shard times its two calls (wall clock, and CPU time of its
process, `time.process_time`). A shard returns global pks, so the merged keys `pk · S + s`
order ties by global pk, as one index does: the merged ranking is one index's, scores and
images, except which of the images tied with the last score kept make the cut
(`top_candidates` keeps any of them, in one index as in a shard).
Importing this module does not import Dask; running the benchmark does.
"""

from __future__ import annotations

import asyncio
import os
import resource
import time
import uuid
from collections.abc import Sequence
from contextlib import ExitStack
from dataclasses import dataclass
from functools import reduce
from operator import add
from typing import Any, Generic, TypeVar

import numpy as np

from viewfinder.indexer.progress import progress_bar
from viewfinder.indexer.weighting import WeightingOptions
from viewfinder.service.evaluation.synthetic_postings import (
    CompactPostings,
    PostingDraw,
    collection_law,
    draw_postings,
    shard_range,
)
from viewfinder.service.evaluation.word_laws import (
    WordLaw,
    law_by_rank,
    word_probabilities,
    word_sampler,
)
from viewfinder.service.search.hamming_scoring import HammingPass, Population, QueryFeatures
from viewfinder.service.search.query import SearchOptions
from viewfinder.service.search.ranking import PendingRanking
from viewfinder.service.search.scoring import (
    ImageWeights,
    Norm,
    QueryVector,
    Ranking,
    ScoringOptions,
    feature_word_positions,
    query_vector,
    within_budget,
)
from viewfinder.service.search.sharded_view import merge_rankings

T = TypeVar("T")
#: Queries run before the timed ones.
WARMUP_QUERIES = 2
_TRIM = "MALLOC_TRIM_THRESHOLD_"


@dataclass(frozen=True)
class ShardBenchmarkOptions:
    """Size and shape of the synthetic collection, its shards and its queries."""

    num_images: int = 1_000_000  # images in the collection, over every shard
    num_shards: int = 2  # shards, one Dask actor on its own one-thread worker process each
    words_per_image: int = 1500  # visual words (features) per image and per query
    num_words: int = 0  # vocabulary size; 0 = the law's own (`WordLaw.num_words`)
    num_queries: int = 20  # timed queries (after `WARMUP_QUERIES`)
    law: str = "measured"  # word frequencies (`word_laws.WordLaw`): measured, real or zipf
    zipf: float = 1.0  # exponent s of P(rank r) ∝ r^-s, with law="zipf"
    flip_probability: float = 113 / 256  # per bit, occurrence vs its word's centre
    shortlist: int = SearchOptions.shortlist  # images each shard returns and the merge keeps
    max_postings: int = ScoringOptions().max_postings  # postings cap per query (0: none)
    block_images: int = 65_536  # pks per generation block (one random stream each)
    # Keep Dask's MALLOC_TRIM_THRESHOLD_ (65536) in the shards' worker processes; False:
    # glibc's default, as in one process.
    dask_malloc_trim: bool = False
    seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "law", WordLaw(self.law).value)  # ValueError names it
        if not 1 <= self.num_shards <= self.num_images:
            raise ValueError(f"num_shards must be in 1..num_images, got {self.num_shards}")
        if self.block_images < 1:
            raise ValueError(f"block_images must be positive, got {self.block_images}")


@dataclass(frozen=True)
class Timed(Generic[T]):
    """A shard's answer to one call, with the call's wall-clock and CPU time (ms)."""

    value: T
    wall_ms: float
    cpu_ms: float


class SyntheticShard:
    """One shard (the object a Dask actor holds): the pks `lo ≤ pk < hi`, every image
    alive and of L2 norm `norm`, and one query's postings at a time (`generate`), ranked
    in two timed calls (`start`, then `finish` under the collection's population)."""

    def __init__(
        self,
        lo: int,
        hi: int,
        norm: float,
        weighting: WeightingOptions,
        scoring: ScoringOptions,
    ) -> None:
        self.lo, self.hi = lo, hi
        self.images = ImageWeights(np.full(hi - lo, norm), np.ones(hi - lo, bool))
        self.weighting, self.scoring = weighting, scoring
        self.compact: CompactPostings | None = None
        self.pending: PendingRanking | None = None

    def generate(self, draw: PostingDraw) -> dict[str, int]:
        """Draw and keep this shard's postings of a query; the postings and bytes held."""
        self.pending = None
        self.compact = CompactPostings.pack(draw_postings(draw, self.lo, self.hi), self.lo)
        return {"postings": self.compact.num_postings, **self.compact.memory()}

    def start(self, vector: QueryVector, features: QueryFeatures) -> Timed[Population]:
        """Decode the postings, cast the votes of `vector`'s `features`; this shard's
        population."""
        assert self.compact is not None, "generate a query's postings first"
        wall, cpu = time.perf_counter(), time.process_time()
        postings = self.compact.decode()
        votes = HammingPass(vector, features, postings, self.weighting, self.scoring)
        self.pending = PendingRanking(self.images, postings.image_pks.size, votes)
        population = self.pending.population()
        return _timed(population, wall, cpu)

    def finish(self, length: int, population: Population) -> Timed[Ranking]:
        """This shard's `length` best images, scored under `population`: global pks `(K,)
        int64` and scores `(K,) float64`, best first, ties by pk."""
        assert self.pending is not None, "start the ranking first"
        wall, cpu = time.perf_counter(), time.process_time()
        ranking = self.pending.finish(length, population)
        own = Ranking(ranking.pks + self.lo, ranking.scores, ranking.num_postings)
        return _timed(own, wall, cpu)


def _timed(value: T, wall: float, cpu: float) -> Timed[T]:
    return Timed(value, (time.perf_counter() - wall) * 1e3, (time.process_time() - cpu) * 1e3)


@dataclass(frozen=True)
class QueryTiming:
    """One query's times (ms): the coordinator's `wall` clock, and per shard `(S,)` the
    wall clock and CPU time of its two calls (`shard_wall`, `shard_cpu`) and of each phase
    (`start_wall`, `finish_wall`)."""

    wall: float
    shard_wall: np.ndarray
    shard_cpu: np.ndarray
    start_wall: np.ndarray
    finish_wall: np.ndarray


class ShardFleet:
    """The coordinator's side: `actors[s]`, the Dask actor of shard `s` (a `SyntheticShard`),
    called through `client`. A query's two phases run as one coroutine on the client's
    event loop, so that the calling thread hands over to the loop once per query, not once
    per call and phase."""

    def __init__(self, client: Any, actors: Sequence[Any], workers: Sequence[str] = ()) -> None:
        self.client = client
        self.actors = list(actors)
        self.workers = list(workers)  # the address of each shard's worker, when known

    @classmethod
    def place(
        cls,
        client: Any,
        num_images: int,
        norm: float,
        weighting: WeightingOptions,
        scoring: ScoringOptions,
    ) -> ShardFleet:
        """One shard actor on each worker of `client`'s cluster, shard `s` on the `s`-th
        worker by address."""
        workers = sorted(client.scheduler_info()["workers"])
        futures = [
            client.submit(
                SyntheticShard,
                *shard_range(num_images, len(workers), s),
                norm,
                weighting,
                scoring,
                actor=True,
                workers=[address],
                allow_other_workers=False,
                key=f"synthetic-shard-{s}-{uuid.uuid4().hex}",
            )
            for s, address in enumerate(workers)
        ]
        return cls(client, [f.result() for f in futures], workers)

    def generate(self, draw: PostingDraw) -> list[dict[str, int]]:
        """Every shard draws and keeps its postings of a query (in parallel)."""
        return [f.result() for f in [a.generate(draw) for a in self.actors]]

    def rank(
        self, vector: QueryVector, features: QueryFeatures, length: int
    ) -> tuple[Ranking, QueryTiming]:
        """The collection's `length` best images for the query (`pks` global, `(K,)
        int64`), from every shard in two phases, and the query's times."""
        wall = time.perf_counter()
        started, finished = self.client.sync(self._phases, vector, features, length)
        merged = merge_rankings([f.value for f in finished], length)
        elapsed = (time.perf_counter() - wall) * 1e3
        num_shards = len(self.actors)
        ranking = Ranking(merged.pks // num_shards, merged.scores, merged.num_postings)
        start_wall = np.array([s.wall_ms for s in started])
        finish_wall = np.array([f.wall_ms for f in finished])
        cpu = np.array([s.cpu_ms + f.cpu_ms for s, f in zip(started, finished, strict=True)])
        timing = QueryTiming(elapsed, start_wall + finish_wall, cpu, start_wall, finish_wall)
        return ranking, timing

    async def _phases(
        self, vector: QueryVector, features: QueryFeatures, length: int
    ) -> tuple[list[Timed[Population]], list[Timed[Ranking]]]:
        """Every shard's votes, the population summed, then every shard's best."""
        started = await asyncio.gather(*(a.start(vector, features) for a in self.actors))
        population = reduce(add, (s.value for s in started))
        finished = await asyncio.gather(*(a.finish(length, population) for a in self.actors))
        return list(started), list(finished)


class SyntheticQueries:
    """The benchmark's queries, drawn as `bench ranking` draws them (the same seed gives the
    same law, centres and query words): `next()` gives a query's weighted words, its
    features and what the shards draw its postings from."""

    def __init__(self, options: ShardBenchmarkOptions, weighting: WeightingOptions) -> None:
        self.options, self.weighting = options, weighting
        self.num_words = options.num_words or WordLaw(options.law).num_words
        self.rng = np.random.default_rng(options.seed)
        p = law_by_rank(options.law, self.num_words, options.zipf)
        probability = word_probabilities(p, self.rng)
        self.draw = word_sampler(probability, self.rng)
        self.centres = self.rng.integers(0, 2**64, self.num_words, dtype=np.uint64)
        self.law = collection_law(
            probability, options.num_images, options.words_per_image, weighting
        )
        # As `_run_in_memory` draws them: a word rarer than one image in N at that rate.
        self.rate = np.maximum(self.law.presence, 1.0 / options.num_images)

    def next(self) -> tuple[QueryVector, QueryFeatures, PostingDraw]:
        options = self.options
        query = self.draw(options.words_per_image)
        weighted = query_vector(query, self.law.idf, self.weighting, Norm.L2)
        vector = within_budget(weighted, options.num_images, options.max_postings)
        features = QueryFeatures(feature_word_positions(vector, query), self.centres[query])
        words = vector.words
        draw = PostingDraw(
            int(self.rng.integers(0, 2**63)),
            self.rate[words],
            self.law.more[words],
            self.centres[words],
            options.num_images,
            options.block_images,
            options.flip_probability,
        )
        return vector, features, draw


def run_shard_benchmark(
    options: ShardBenchmarkOptions = ShardBenchmarkOptions(), progress: bool = True
) -> dict[str, Any]:
    """Run the benchmark on a new `LocalCluster` of `num_shards` one-thread workers; the
    report (see `_report`)."""
    import dask

    from viewfinder.indexer.cluster import connect, serving_settings

    weighting = WeightingOptions()
    scoring = ScoringOptions(max_postings=options.max_postings)
    queries = SyntheticQueries(options, weighting)
    timings: list[QueryTiming] = []
    held: list[list[dict[str, int]]] = []
    with ExitStack() as stack:
        with dask.config.set(serving_settings(options.dask_malloc_trim)):
            client = connect("", options.num_shards, stack)
        fleet = ShardFleet.place(client, options.num_images, queries.law.norm, weighting, scoring)
        bar = progress_bar(
            total=WARMUP_QUERIES + options.num_queries, desc="queries", enabled=progress
        )
        for i in range(WARMUP_QUERIES + options.num_queries):
            vector, features, draw = queries.next()
            shard_memory = fleet.generate(draw)
            _, timing = fleet.rank(vector, features, options.shortlist)
            if i >= WARMUP_QUERIES:
                timings.append(timing)
                held.append(shard_memory)
            bar.update(1)
        bar.close()
        states = client.run(_worker_state)
        workers = [states[address] for address in fleet.workers]
    return _report(options, queries.num_words, timings, held, workers)


def _worker_state() -> dict[str, Any]:
    """A worker process's peak RSS (MB) and its `MALLOC_TRIM_THRESHOLD_` (None: unset)."""
    return {"peak_rss_mb": _peak_rss_mb(), "malloc_trim_threshold": os.environ.get(_TRIM)}


def _peak_rss_mb() -> float:
    """This process's peak resident set size (MB)."""
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)


def _p(values: Any, q: float) -> float:
    return round(float(np.percentile(values, q)), 3)


def _report(
    options: ShardBenchmarkOptions,
    num_words: int,
    timings: list[QueryTiming],
    held: list[list[dict[str, int]]],
    workers: list[dict[str, Any]],
) -> dict[str, Any]:
    """The report: latencies (ms) at the coordinator (`p50_ms`, `p95_ms`) and per shard
    (wall clock and CPU time of its two calls); `overhead_*`, the coordinator's wall clock
    less the slowest shard's for the same query; `round_trips_p50_ms`, the coordinator's
    wall clock less the slowest shard of each phase (two round trips, the population sum
    and the merge); postings per query over every shard; bytes per posting held in the
    shards' compact form (signatures are per occurrence); peak RSS (MB) of the coordinator
    and of each shard's worker process (generation included)."""
    ranges = [
        shard_range(options.num_images, options.num_shards, s) for s in range(options.num_shards)
    ]
    wall = np.array([t.wall for t in timings])
    shard_wall = np.array([t.shard_wall for t in timings])  # (Q, S)
    shard_cpu = np.array([t.shard_cpu for t in timings])
    overhead = wall - shard_wall.max(axis=1)
    critical = np.array([t.start_wall.max() + t.finish_wall.max() for t in timings])
    postings = np.array([sum(s["postings"] for s in query) for query in held])
    groups = ("image_pks", "tfs", "signatures", "directory")
    by_group = {g: sum(s[g] for query in held for s in query) / postings.sum() for g in groups}
    return {
        "num_images": options.num_images,
        "shards": options.num_shards,
        "images_per_shard": [hi - lo for lo, hi in ranges],
        "partition": "contiguous pk ranges: shard s holds [s*N//S, (s+1)*N//S)",
        "words_per_image": options.words_per_image,
        "num_words": num_words,
        "law": options.law,
        "zipf": options.zipf if options.law == "zipf" else None,
        "num_queries": options.num_queries,
        "shortlist": options.shortlist,
        "max_postings": options.max_postings,
        "timed": "per query at the coordinator: both phases on every shard (decode, Hamming "
        "votes, population; scores and top K), the population sum and the merge",
        "p50_ms": _p(wall, 50),
        "p95_ms": _p(wall, 95),
        "shard_wall_p50_ms": [_p(shard_wall[:, s], 50) for s in range(options.num_shards)],
        "shard_cpu_p50_ms": [_p(shard_cpu[:, s], 50) for s in range(options.num_shards)],
        "shard_cpu_p95_ms": [_p(shard_cpu[:, s], 95) for s in range(options.num_shards)],
        "overhead_p50_ms": _p(overhead, 50),
        "overhead_p95_ms": _p(overhead, 95),
        "round_trips_p50_ms": _p(wall - critical, 50),
        "postings_per_query": {
            "mean": int(postings.mean()),
            "p50": int(np.percentile(postings, 50)),
            "max": int(postings.max()),
        },
        "bytes_per_posting_in_memory": round(sum(by_group.values()), 3),
        "bytes_per_posting_by_part": {g: round(v, 3) for g, v in by_group.items()},
        "flip_probability": options.flip_probability,
        "seed": options.seed,
        "peak_rss_mb": _peak_rss_mb(),
        "shard_peak_rss_mb": [w["peak_rss_mb"] for w in workers],
        "shard_malloc_trim_threshold": workers[0]["malloc_trim_threshold"],
    }
