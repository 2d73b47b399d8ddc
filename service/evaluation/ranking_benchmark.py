"""Ranking latency at scale on a synthetic index (`viewfinder bench ranking`).

Fills a temporary index with `num_images` synthetic images of `words_per_image` visual
words drawn from a Zipf law over the vocabulary (word frequencies in natural images and in
visual vocabularies are heavy-tailed; Sivic & Zisserman 2003 §4.1), written and prepared
through the same storage path as a real build (batched segments, norms, the frozen
weighting, compaction, and random descriptor codes of the default width so the size on
disk is a real index's), then times `rank` — posting reads, tf-idf scoring and the top-K
shortlist, in one read transaction per query — for fresh queries drawn from the same law.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from viewfinder.indexer.descriptor_code import DescriptorCodeOptions
from viewfinder.indexer.vocabulary import VocabularyOptions
from viewfinder.indexer.weighting import WeightingOptions
from viewfinder.service.search.query import SearchOptions, rank
from viewfinder.service.search.scoring import ScoringOptions
from viewfinder.service.search.snapshot import load_snapshot
from viewfinder.service.search.visual_index import entry_norms, freeze_weighting
from viewfinder.storage.catalogue import NewImage
from viewfinder.storage.index_store import IndexStore


@dataclass(frozen=True)
class RankingBenchmarkOptions:
    """Size and shape of the synthetic index."""

    num_images: int = 100_000  # images in the index
    words_per_image: int = 1000  # visual words (features) per image
    num_words: int = 0  # vocabulary size; 0 = the default tree's branching ** depth
    num_queries: int = 200  # timed queries (after 10 warm-up queries)
    zipf: float = 1.0  # exponent s of P(rank r) ∝ r^-s
    shortlist: int = SearchOptions.shortlist  # candidates returned by each ranking (a search's)
    batch_images: int = 10_000  # images per written segment
    code_dims: int = DescriptorCodeOptions().dims  # bytes of descriptor code per feature (0 = none)
    seed: int = 0


def zipf_sampler(num_words: int, exponent: float, rng: np.random.Generator):
    """A function drawing `(n,) int32` word ids with Zipf-distributed frequencies; the
    frequency rank of each word id is a random permutation."""
    p = 1.0 / np.arange(1, num_words + 1, dtype=np.float64) ** exponent
    cdf = np.cumsum(p / p.sum())
    word_of_rank = rng.permutation(num_words).astype(np.int32)

    def draw(n: int) -> np.ndarray:
        ranks = np.minimum(np.searchsorted(cdf, rng.random(n)), num_words - 1)
        return word_of_rank[ranks]

    return draw


def run_ranking_benchmark(options: RankingBenchmarkOptions = RankingBenchmarkOptions(),
                          workdir: Path | None = None, progress: bool = True) -> dict[str, Any]:
    vocab = VocabularyOptions()
    num_words = options.num_words or vocab.branching ** vocab.depth
    rng = np.random.default_rng(options.seed)
    draw = zipf_sampler(num_words, options.zipf, rng)
    weighting = WeightingOptions()
    with tempfile.TemporaryDirectory(dir=workdir) as tmp:
        store = IndexStore(Path(tmp) / "bench.sqlite")
        build_start = time.perf_counter()
        n = options.words_per_image
        bar = tqdm(total=options.num_images, desc="synthetic index", unit="img", disable=not progress)
        for start in range(0, options.num_images, options.batch_images):
            count = min(options.batch_images, options.num_images - start)
            words = draw(count * n).reshape(count, n)
            geometry = np.empty((count, n, 4), np.float32)
            geometry[..., 0] = rng.random((count, n)) * 1024
            geometry[..., 1] = rng.random((count, n)) * 768
            geometry[..., 2] = 2 + rng.random((count, n)) * 30
            geometry[..., 3] = rng.random((count, n)) * 360
            codes = (rng.integers(-127, 128, (count, n, options.code_dims), dtype=np.int8)
                     if options.code_dims else [None] * count)
            entries = [NewImage(f"synthetic/{start + i:07d}", 1024, 768, geometry[i], words[i],
                                codes=codes[i]) for i in range(count)]
            store.add_images(entries, entry_norms(entries, num_words, weighting))
            bar.update(count)
        bar.close()
        freeze_weighting(store, num_words, weighting)
        store.compact()
        build_seconds = time.perf_counter() - build_start
        size = store.size_bytes() or 0

        with store.read() as reader:
            snapshot = load_snapshot(reader, num_words)
        scoring = ScoringOptions()
        latencies, postings = [], []
        for i in range(options.num_queries + 10):
            query = draw(n)
            t = time.perf_counter()
            with store.read() as reader:
                result = rank(reader, load_snapshot(reader, num_words, snapshot), query, options.shortlist,
                              weighting, scoring)
            elapsed = (time.perf_counter() - t) * 1e3
            if i >= 10:
                latencies.append(elapsed)
                postings.append(result.num_postings)
        store.close()
    lat = np.asarray(latencies)
    return {"num_images": options.num_images, "words_per_image": n, "num_words": num_words,
            "zipf": options.zipf, "num_queries": options.num_queries, "code_dims": options.code_dims,
            "p50_ms": round(float(np.percentile(lat, 50)), 3), "p95_ms": round(float(np.percentile(lat, 95)), 3),
            "mean_postings_per_query": int(np.mean(postings)),
            "bytes_per_image": round(size / options.num_images, 1), "build_seconds": round(build_seconds, 1)}
