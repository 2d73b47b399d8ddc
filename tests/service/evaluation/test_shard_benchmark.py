"""The sharded ranking benchmark: shards draw exactly the one-shard postings between them,
the merged ranking over Dask actors on a real `LocalCluster` is one process's ranking of
every image, and `viewfinder bench shards` prints one JSON line."""

from __future__ import annotations

import json
from contextlib import ExitStack

import numpy as np
from typer.testing import CliRunner

from viewfinder.indexer.weighting import WeightingOptions
from viewfinder.service.cli import app
from viewfinder.service.evaluation.shard_benchmark import (
    ShardBenchmarkOptions,
    ShardFleet,
    SyntheticQueries,
)
from viewfinder.service.evaluation.synthetic_postings import (
    CompactPostings,
    draw_postings,
    shard_range,
)
from viewfinder.service.search.hamming_scoring import hamming_scores
from viewfinder.service.search.scoring import ImageWeights, ScoringOptions, top_candidates
from viewfinder.storage.inverted_file import Postings

#: 20 000 images in blocks of 2 048, so that the shards' ranges cut blocks.
OPTIONS = ShardBenchmarkOptions(
    num_images=20_000,
    num_shards=3,
    words_per_image=300,
    num_words=20_000,
    shortlist=50,
    max_postings=60_000,
    block_images=2_048,
    seed=7,
)
WEIGHTING = WeightingOptions()
SCORING = ScoringOptions(max_postings=OPTIONS.max_postings)


def _by_posting(postings: Postings) -> list[tuple[int, int, int, tuple[int, ...]]]:
    """Each posting as (word, pk, tf, its signatures), in the order given."""
    ends = np.cumsum(postings.tfs.astype(np.int64))
    signatures = np.split(postings.signatures, ends[:-1])
    return [
        (int(w), int(pk), int(tf), tuple(int(s) for s in sig))
        for w, pk, tf, sig in zip(
            postings.word_index, postings.image_pks, postings.tfs, signatures, strict=True
        )
    ]


def test_the_shards_draw_the_postings_of_one_shard_between_them() -> None:
    _, _, draw = SyntheticQueries(OPTIONS, WEIGHTING).next()
    whole = _by_posting(draw_postings(draw, 0, OPTIONS.num_images))
    parts = [
        _by_posting(draw_postings(draw, *shard_range(OPTIONS.num_images, 3, s))) for s in range(3)
    ]
    assert len(whole) > 10_000 and all(parts)
    # Equal to the shards' postings sorted: `whole` is by word, then pk.
    assert sorted(p for part in parts for p in part) == whole


def test_compact_postings_decode_to_what_was_packed() -> None:
    _, _, draw = SyntheticQueries(OPTIONS, WEIGHTING).next()
    lo, hi = shard_range(OPTIONS.num_images, 3, 1)
    postings = draw_postings(draw, lo, hi)
    compact = CompactPostings.pack(postings, lo)
    decoded = compact.decode()
    assert decoded.image_pks.dtype == np.int32 and decoded.tfs.dtype == np.uint16
    assert np.array_equal(decoded.image_pks + lo, postings.image_pks)
    for field in ("word_index", "tfs", "signatures"):
        assert np.array_equal(getattr(decoded, field), getattr(postings, field))
    memory = compact.memory()
    assert memory["signatures"] == 8 * int(postings.tfs.sum())
    assert memory["image_pks"] < 4 * postings.tfs.size  # Elias–Fano: fewer bits than int32


def test_merged_ranking_over_actors_is_one_process_ranking_of_every_image() -> None:
    from viewfinder.indexer.cluster import connect

    queries = SyntheticQueries(OPTIONS, WEIGHTING)
    size = OPTIONS.num_images
    images = ImageWeights(np.full(size, queries.law.norm), np.ones(size, bool))
    with ExitStack() as stack:
        client = connect("", OPTIONS.num_shards, stack)
        fleet = ShardFleet.place(client, size, queries.law.norm, WEIGHTING, SCORING)
        for _ in range(3):
            vector, features, draw = queries.next()
            held = fleet.generate(draw)
            merged, timing = fleet.rank(vector, features, OPTIONS.shortlist)
            whole = draw_postings(draw, 0, size)
            one = Postings(
                whole.word_index, whole.image_pks.astype(np.int32), whole.tfs, whole.signatures
            )
            every = hamming_scores(vector, features, one, images, WEIGHTING, SCORING).all()
            expected = top_candidates(every, OPTIONS.shortlist, 0)
            assert sum(h["postings"] for h in held) == one.image_pks.size
            assert merged.num_postings == one.image_pks.size
            assert merged.pks.size == OPTIONS.shortlist
            np.testing.assert_allclose(merged.scores, expected.scores, rtol=0, atol=1e-9)
            # `top_candidates` takes any of the images tied with the last score kept: the
            # images above it are the same, in the same order; those tied score as much.
            above = expected.scores > expected.scores[-1] + 1e-9
            assert np.array_equal(merged.pks[above], expected.pks[above])
            np.testing.assert_allclose(every[merged.pks], merged.scores, rtol=0, atol=1e-9)
            assert timing.wall >= timing.shard_wall.max() > 0 and timing.shard_cpu.size == 3


def test_the_command_prints_one_json_line() -> None:
    shards = 2
    args = ["bench", "shards", "--num-images", "3000", "--shards", str(shards)]
    args += ["--words-per-image", "100", "--num-words", "5000", "--num-queries", "3", "-q"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 1
    report = json.loads(lines[0])
    assert report["num_images"] == 3000 and report["shards"] == shards
    assert report["images_per_shard"] == [1500, 1500]
    assert 0 < report["p50_ms"] <= report["p95_ms"]
    assert len(report["shard_cpu_p50_ms"]) == shards and min(report["shard_cpu_p50_ms"]) > 0
    assert isinstance(report["overhead_p50_ms"], float)
    assert report["postings_per_query"]["p50"] > 0
    assert report["bytes_per_posting_in_memory"] > 8  # a signature per occurrence at least
    assert report["peak_rss_mb"] > 0 and len(report["shard_peak_rss_mb"]) == shards
