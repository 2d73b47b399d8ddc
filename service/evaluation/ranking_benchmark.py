"""Ranking latency at scale on a synthetic index (`viewfinder bench ranking`).

Fills a temporary index with `num_images` synthetic images of `words_per_image` visual
words, written and prepared through the same storage path as a real build (batched
segments, norms, the frozen weighting and stop list, compaction, and random descriptor
codes of the default width so the size on disk is a real index's), then times `rank` —
posting reads, Hamming-embedding scoring (the default ranking; `hamming=False` for plain
tf-idf) and the top-K shortlist, in one read transaction per query — for fresh queries of
`words_per_image` words drawn from the same law. Everything is materialised: every image's
words, keypoints, codes and a 64-bit signature per occurrence. With `in_memory` nothing
is written: each query's postings are generated in memory from the same laws and only the
scoring and shortlist are timed (for sizes whose index does not fit the machine: 10⁶
images × 1,500 words would take ≈ 87 GB).

What makes the figure realistic is what a query reads, so both laws below are measured
on a real index (`bench scale` with 100,000 distractors: 100,288 images, 156,014 words with
postings, 988 features and 930 postings per image, the default tree and weighting):

- Word frequencies (`law="measured"`, the default): the rank-frequency curve of that
  index, kept as `MEASURED_WORD_LAW` (knots of `log p` against `log rank`, interpolated,
  stretched in rank to `num_words`). It is far flatter than Zipf's `s = 1` at the head
  (local exponent ≈ 0.5 up to rank 10⁴, then a cut-off: 93 % of the occurrences fall in
  the top 50,000 words), so its postings are much longer: a real 100k-image query reads
  ≈ 1.4 · 10⁶ postings, Zipf `s = 1` over 10⁶ words ≈ 3.5 · 10⁵. `law="zipf"` draws
  `P(rank r) ∝ r^-zipf` instead. The default vocabulary is the measured index's 156,014
  words (the leaves a trained default tree has), not the tree's nominal `k^L`. That
  index's distractors are perturbed views of 120 demo photos, which concentrate its
  words: `law="real"` is the curve of the benchmarks plus 16,376 real photos, with a
  vocabulary trained on that collection (424,746 words; `word_laws.REAL_PHOTO_WORD_LAW`).
- Signatures: each word has a random centre; a database occurrence is its word's centre
  with each bit flipped with probability `flip_probability`, a query feature is the
  centre, so a (query feature, occurrence) pair of a word differs in Binomial(64, p) bits.
  `p = 113/256` makes P(h ≤ 24), the share of pairs passing the Hamming test, 17.3 %; the
  real index's is 16.8 % (2.1 · 10⁷ pairs of 12 benchmark queries; mean distance 29.2).

The report gives the latency percentiles (wall clock, and CPU time of the process: on a
shared machine the wall clock also counts the time other processes held the cores), the
postings and occurrences a query reads, the share of its pairs that passed the Hamming
test, the build time, bytes per image and the peak RSS of the process.
"""

from __future__ import annotations

import resource
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from viewfinder.indexer.descriptor_code import DescriptorCodeOptions
from viewfinder.indexer.hamming import hamming_distances
from viewfinder.indexer.progress import progress_bar
from viewfinder.indexer.weighting import WeightingOptions
from viewfinder.service.evaluation.synthetic_postings import collection_law, flip_noise
from viewfinder.service.evaluation.word_laws import (
    WordLaw,
    law_by_rank,
    word_probabilities,
    word_sampler,
)
from viewfinder.service.search.hamming_scoring import QueryFeatures, hamming_scores
from viewfinder.service.search.query import SearchOptions
from viewfinder.service.search.ranking import RankingQuery, rank
from viewfinder.service.search.scoring import (
    ImageWeights,
    ScoringOptions,
    feature_word_positions,
    query_vector,
    score_postings,
    top_candidates,
    within_budget,
)
from viewfinder.service.search.snapshot import load_snapshot
from viewfinder.service.search.visual_index import entry_norms, freeze_weighting
from viewfinder.storage.catalogue import NewImage
from viewfinder.storage.index_store import IndexStore
from viewfinder.storage.inverted_file import Postings


@dataclass(frozen=True)
class RankingBenchmarkOptions:
    """Size and shape of the synthetic index."""

    num_images: int = 100_000  # images in the index
    words_per_image: int = 1000  # visual words (features) per image
    num_words: int = 0  # vocabulary size; 0 = the law's own (`WordLaw.num_words`)
    num_queries: int = 200  # timed queries (after 10 warm-up queries)
    law: str = "measured"  # word frequencies (`word_laws.WordLaw`): measured, real or zipf
    zipf: float = 1.0  # exponent s of P(rank r) ∝ r^-s, with law="zipf"
    hamming: bool = True  # signatures and Hamming-embedding ranking; False: tf-idf, no signatures
    flip_probability: float = (
        113 / 256
    )  # per bit, occurrence vs its word's centre (a multiple of 1/256)
    shortlist: int = SearchOptions.shortlist  # candidates returned by each ranking (a search's)
    batch_images: int = 10_000  # images per written segment
    code_dims: int = DescriptorCodeOptions().dims  # bytes of descriptor code per feature (0 = none)
    seed: int = 0
    # Write nothing: generate each query's postings in memory from the same laws and time
    # the scoring and shortlist alone (for sizes whose index does not fit the machine).
    in_memory: bool = False
    max_postings: int = (
        ScoringOptions().max_postings
    )  # the ranking's cap on postings read per query (0: none)
    # With `in_memory` and Hamming embedding: every occurrence and query feature also gets
    # a random angle and scale code, and each query is scored without and with weak
    # geometric consistency, one after the other, both timed.
    weak_geometry: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "law", WordLaw(self.law).value)  # ValueError names it
        if not 0 <= self.flip_probability <= 1:
            raise ValueError(f"flip_probability must be in [0, 1], got {self.flip_probability}")


def run_ranking_benchmark(
    options: RankingBenchmarkOptions = RankingBenchmarkOptions(),
    workdir: Path | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    num_words = options.num_words or WordLaw(options.law).num_words
    rng = np.random.default_rng(options.seed)
    p = law_by_rank(options.law, num_words, options.zipf)
    probability = word_probabilities(p, rng)
    draw = word_sampler(probability, rng)
    centres = rng.integers(0, 2**64, num_words, dtype=np.uint64)  # each word's signature centre
    weighting = WeightingOptions()
    if options.in_memory:
        return _run_in_memory(options, num_words, probability, draw, centres, rng, weighting)
    with tempfile.TemporaryDirectory(dir=workdir) as tmp:
        store = IndexStore(Path(tmp) / "bench.sqlite")
        build_start = time.perf_counter()
        n = options.words_per_image
        bar = progress_bar(
            total=options.num_images, desc="synthetic index", unit="img", enabled=progress
        )
        for start in range(0, options.num_images, options.batch_images):
            count = min(options.batch_images, options.num_images - start)
            words = draw(count * n).reshape(count, n)
            signatures = (
                (
                    centres[words]
                    ^ flip_noise(count * n, options.flip_probability, rng).reshape(count, n)
                )
                if options.hamming
                else [None] * count
            )
            geometry = np.empty((count, n, 4), np.float32)
            geometry[..., 0] = rng.random((count, n)) * 1024
            geometry[..., 1] = rng.random((count, n)) * 768
            geometry[..., 2] = 2 + rng.random((count, n)) * 30
            geometry[..., 3] = rng.random((count, n)) * 360
            codes = (
                rng.integers(-127, 128, (count, n, options.code_dims), dtype=np.int8)
                if options.code_dims
                else [None] * count
            )
            entries = [
                NewImage(
                    f"synthetic/{start + i:07d}",
                    1024,
                    768,
                    geometry[i],
                    words[i],
                    codes=codes[i],
                    signatures=signatures[i],
                )
                for i in range(count)
            ]
            store.add_images(entries, entry_norms(entries, num_words, weighting))
            del entries, words, signatures, geometry, codes
            bar.update(count)
        bar.close()
        freeze_weighting(store, num_words, weighting)
        store.compact()
        build_seconds = time.perf_counter() - build_start
        size = store.size_bytes() or 0

        with store.read() as reader:
            snapshot = load_snapshot(reader, num_words)
        scoring = ScoringOptions(hamming=options.hamming, max_postings=options.max_postings)
        latencies, cpu, postings, occurrences, passed, pairs = [], [], [], [], [], []
        for i in range(options.num_queries + 10):
            query = draw(n)
            query_signatures = centres[query] if options.hamming else None
            t, c = time.perf_counter(), time.process_time()
            with store.read() as reader:
                result = rank(
                    reader,
                    load_snapshot(reader, num_words, snapshot),
                    RankingQuery(query, query_signatures),
                    options.shortlist,
                    weighting,
                    scoring,
                )
            elapsed, elapsed_cpu = (time.perf_counter() - t) * 1e3, (time.process_time() - c) * 1e3
            if i >= 10:
                latencies.append(elapsed)
                cpu.append(elapsed_cpu)
                postings.append(result.num_postings)
            if i < 10 and options.hamming:  # outside the timing: what the warm-up queries read
                read, tested, close = _pairs(
                    store, snapshot, query, query_signatures, weighting, scoring
                )
                occurrences.append(read)
                pairs.append(tested)
                passed.append(close)
        store.close()
    lat = np.asarray(latencies)
    return {
        "num_images": options.num_images,
        "words_per_image": n,
        "num_words": num_words,
        "law": options.law,
        "zipf": options.zipf if options.law == "zipf" else None,
        "ranking": scoring.ranking.value,
        "num_queries": options.num_queries,
        "code_dims": options.code_dims,
        "materialised": "every image, word, keypoint, code"
        + (" and signature" if options.hamming else ""),
        **_latency_figures(lat, cpu, postings),
        "occurrences_per_query": int(np.mean(occurrences)) if occurrences else None,
        "pairs_per_query": int(np.mean(pairs)) if pairs else None,
        "hamming_pass_share": round(float(np.sum(passed) / max(np.sum(pairs), 1)), 4)
        if pairs
        else None,
        "flip_probability": options.flip_probability if options.hamming else None,
        "bytes_per_image": round(size / options.num_images, 1),
        "build_seconds": round(build_seconds, 1),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }


def _latency_figures(lat: np.ndarray, cpu: list[float], postings: list[int]) -> dict[str, Any]:
    """The report's wall-clock and CPU percentiles (ms) and postings read per query."""
    return {
        "p50_ms": round(float(np.percentile(lat, 50)), 3),
        "p95_ms": round(float(np.percentile(lat, 95)), 3),
        **_cpu_percentiles(cpu),
        "postings_per_query": {
            "mean": int(np.mean(postings)),
            "p50": int(np.percentile(postings, 50)),
            "max": int(np.max(postings)),
        },
        "mean_postings_per_query": int(np.mean(postings)),
    }


def _cpu_percentiles(cpu_ms: list[float]) -> dict[str, float]:
    """p50 and p95 of the CPU time of this process per query (ms): on a shared machine the
    wall-clock figures also count the time other processes held the cores."""
    return {
        "p50_cpu_ms": round(float(np.percentile(cpu_ms, 50)), 3),
        "p95_cpu_ms": round(float(np.percentile(cpu_ms, 95)), 3),
    }


def _pairs(
    store: IndexStore,
    snapshot: Any,
    query: np.ndarray,
    query_signatures: np.ndarray,
    weighting: WeightingOptions,
    scoring: ScoringOptions,
) -> tuple[int, int, int]:
    """Occurrences a query reads, its (query feature, occurrence) pairs of a word, and
    how many of them pass the Hamming test."""
    vector = query_vector(query, snapshot.idf, weighting, scoring.norm)
    postings = store.read_postings(vector.words)
    if postings.signatures is None:
        return 0, 0, 0
    positions = feature_word_positions(vector, query)
    per_word = np.bincount(positions[positions >= 0], minlength=vector.words.size)
    occurrence_word = np.repeat(postings.word_index, postings.tfs)
    # Query features grouped by word: the k-th of word w is order[first[w] + k].
    order = np.argsort(positions, kind="stable")
    order = order[positions[order] >= 0]
    first = np.searchsorted(positions[order], np.arange(vector.words.size))
    close = 0
    for k in range(int(per_word.max(initial=0))):
        # Each word's k-th query feature against the occurrences of its word.
        kth = np.full(vector.words.size, -1, np.int64)
        has = per_word > k
        kth[has] = order[first[has] + k]
        mine = kth[occurrence_word] >= 0
        distance = hamming_distances(
            postings.signatures[mine], query_signatures[kth[occurrence_word[mine]]]
        )
        close += int(np.count_nonzero(distance <= scoring.hamming_threshold))
    return int(postings.signatures.size), int(per_word[occurrence_word].sum()), close


def _run_in_memory(
    options: RankingBenchmarkOptions,
    num_words: int,
    probability: np.ndarray,
    draw: Any,
    centres: np.ndarray,
    rng: np.random.Generator,
    weighting: WeightingOptions,
) -> dict[str, Any]:
    """`rank` without the posting read, on postings generated in memory (nothing is written).

    An image holds word `w` with probability `1 − exp(−n p_w)` (Poisson occurrences), so the
    df of `w` is that share of `num_images`, the idf is the one `prepare` would freeze from
    those df (stop list included), and a query's posting of `w` lists random images at
    that rate, with tf 2 at the Poisson rate of more than one occurrence (tf 1 otherwise).
    Signatures follow the module's model. Every image is given the expected L2 norm (the
    cost does not depend on the norms). Timed: `hamming_scores` (or `score_postings`) and
    the top-K shortlist, per query.
    """
    n, size = options.words_per_image, options.num_images
    law = collection_law(probability, size, n, weighting)
    idf, presence, more = law.idf, law.presence, law.more
    df = np.rint(presence * size).astype(np.int64)
    norms, alive = np.full(size, law.norm), np.ones(size, bool)
    scoring = ScoringOptions(hamming=options.hamming, max_postings=options.max_postings)
    latencies, cpu, postings, occurrences, words_read = [], [], [], [], []
    wgc_latencies: list[float] = []
    for i in range(options.num_queries + 2):
        query = draw(n)
        weighted = query_vector(query, idf, weighting, scoring.norm)
        vector = within_budget(weighted, size, scoring.max_postings)
        pk_parts, tf_parts, index_parts = [], [], []
        for j, w in enumerate(vector.words):
            gaps = rng.geometric(max(presence[w], 1.0 / size), int(1.2 * df[w]) + 16)
            pks = np.cumsum(gaps) - 1
            pks = pks[pks < size].astype(np.int32)
            pk_parts.append(pks)
            tf_parts.append(np.where(rng.random(pks.size) < more[w], 2, 1).astype(np.uint16))
            index_parts.append(np.full(pks.size, j, np.int32))
        pks, tfs, word_index = (
            np.concatenate(pk_parts),
            np.concatenate(tf_parts),
            np.concatenate(index_parts),
        )
        t, c = time.perf_counter(), time.process_time()
        if options.hamming:
            occurrence_words = np.repeat(vector.words[word_index], tfs)
            signatures = centres[occurrence_words] ^ flip_noise(
                occurrence_words.size, options.flip_probability, rng
            )
            geometry = query_geometry = None
            if options.weak_geometry:
                geometry = rng.integers(0, 1 << 16, occurrence_words.size).astype(np.uint16)
                query_geometry = rng.integers(0, 1 << 16, query.size).astype(np.uint16)
            del occurrence_words
            features = QueryFeatures(
                feature_word_positions(vector, query), centres[query], query_geometry
            )
            read = Postings(word_index, pks, tfs, signatures, geometry)
            images = ImageWeights(norms, alive)
            if options.weak_geometry:
                t = time.perf_counter()
                wgc = replace(scoring, weak_geometry=True)
                scored = hamming_scores(vector, features, read, images, weighting, wgc)
                top_candidates(scored.top(options.shortlist), options.shortlist, pks.size)
                if i >= 2:
                    wgc_latencies.append((time.perf_counter() - t) * 1e3)
            t, c = time.perf_counter(), time.process_time()
            scored = hamming_scores(vector, features, read, images, weighting, scoring)
            scores = scored.top(options.shortlist)
        else:
            postings_read = Postings(word_index, pks, tfs)
            scores = score_postings(
                vector, postings_read, ImageWeights(norms, alive), weighting, scoring.norm
            )
        top_candidates(scores, options.shortlist, pks.size)
        elapsed, elapsed_cpu = (time.perf_counter() - t) * 1e3, (time.process_time() - c) * 1e3
        if i >= 2:  # two warm-up queries
            latencies.append(elapsed)
            cpu.append(elapsed_cpu)
            postings.append(pks.size)
            occurrences.append(int(tfs.sum()))
            words_read.append(vector.words.size / max(weighted.words.size, 1))
    lat = np.asarray(latencies)
    wgc: dict[str, Any] = {}
    if wgc_latencies:
        wgc_p50 = float(np.percentile(wgc_latencies, 50))
        wgc = {
            "weak_geometry": {
                "p50_ms": round(wgc_p50, 3),
                "p95_ms": round(float(np.percentile(wgc_latencies, 95)), 3),
                "ratio_p50": round(wgc_p50 / float(np.percentile(lat, 50)), 3),
                "note": "each query scored with weak geometric consistency right before the "
                "same postings without it (p50_ms above); random angle and scale codes",
            }
        }
    return {
        **wgc,
        "num_images": size,
        "words_per_image": n,
        "num_words": num_words,
        "law": options.law,
        "zipf": options.zipf if options.law == "zipf" else None,
        "ranking": scoring.ranking.value,
        "num_queries": options.num_queries,
        "materialised": "nothing written: each query's postings generated in memory; timed: "
        "scoring and the top-K shortlist, not the posting read",
        **_latency_figures(lat, cpu, postings),
        "occurrences_per_query": int(np.mean(occurrences)),
        "max_postings": options.max_postings,
        "share_of_words_read": round(float(np.mean(words_read)), 4),
        "flip_probability": options.flip_probability if options.hamming else None,
        "stop_words": int(np.count_nonzero((df > 0) & (idf == 0))),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }
