"""The synthetic ranking benchmark: it runs end to end and reports what it measured."""

from __future__ import annotations

import numpy as np

from viewfinder.service.evaluation.ranking_benchmark import RankingBenchmarkOptions, run_ranking_benchmark, zipf_sampler


def _run(tmp_path, **kwargs):
    options = RankingBenchmarkOptions(num_images=300, words_per_image=40, num_words=2000, num_queries=5,
                                      batch_images=100, **kwargs)
    return run_ranking_benchmark(options, tmp_path, progress=False)


def test_reports_latency_and_size(tmp_path):
    result = _run(tmp_path)
    assert result["num_images"] == 300 and result["code_dims"] == 32
    assert 0 < result["p50_ms"] <= result["p95_ms"]
    assert result["mean_postings_per_query"] > 0
    # 40 features × (16-byte keypoint record + 32-byte code) is a floor for the size.
    assert result["bytes_per_image"] > 40 * (16 + 32)
    assert list(tmp_path.iterdir()) == []  # the temporary index is removed


def test_descriptor_codes_are_counted_in_the_size(tmp_path):
    with_codes, without = _run(tmp_path), _run(tmp_path, code_dims=0)
    assert with_codes["bytes_per_image"] - without["bytes_per_image"] > 40 * 32 * 0.9


def test_zipf_sampler_is_heavy_tailed():
    draw = zipf_sampler(1000, 1.0, np.random.default_rng(0))
    words = draw(20000)
    assert words.min() >= 0 and words.max() < 1000
    counts = np.sort(np.bincount(words, minlength=1000))[::-1]
    assert counts[0] > 20 * counts[100]
