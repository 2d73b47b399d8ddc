"""The synthetic ranking benchmark: it runs end to end and reports what it measured."""

from __future__ import annotations

import numpy as np
import pytest

from viewfinder.service.evaluation.ranking_benchmark import (
    RankingBenchmarkOptions,
    run_ranking_benchmark,
)
from viewfinder.service.evaluation.synthetic_postings import flip_noise
from viewfinder.service.evaluation.word_laws import law_by_rank


def _run(tmp_path, **kwargs):
    options = RankingBenchmarkOptions(
        num_images=300,
        words_per_image=40,
        num_words=2000,
        num_queries=5,
        batch_images=100,
        **kwargs,
    )
    return run_ranking_benchmark(options, tmp_path, progress=False)


def test_reports_latency_and_size(tmp_path):
    result = _run(tmp_path)
    assert result["num_images"] == 300 and result["code_dims"] == 32
    assert 0 < result["p50_ms"] <= result["p95_ms"]
    assert 0 < result["p50_cpu_ms"] <= result["p95_cpu_ms"]
    assert result["mean_postings_per_query"] > 0
    # 40 features × (16-byte keypoint record + 32-byte code) is a floor for the size.
    assert result["bytes_per_image"] > 40 * (16 + 32)
    assert list(tmp_path.iterdir()) == []  # the temporary index is removed


def test_descriptor_codes_are_counted_in_the_size(tmp_path):
    with_codes, without = _run(tmp_path), _run(tmp_path, code_dims=0)
    assert with_codes["bytes_per_image"] - without["bytes_per_image"] > 40 * 32 * 0.9


def test_hamming_ranking_reads_signatures_that_pass_at_the_set_rate(tmp_path):
    result = _run(tmp_path)
    assert result["ranking"] == "hamming" and result["law"] == "measured"
    # Binomial(64, 113/256) bits: P(h ≤ 24) = 0.173.
    assert 0.12 < result["hamming_pass_share"] < 0.23
    assert result["pairs_per_query"] >= result["occurrences_per_query"] > 0
    assert (
        result["peak_rss_mb"] > 0
        and result["postings_per_query"]["max"] >= result["postings_per_query"]["p50"]
    )


def test_tf_idf_ranking_writes_no_signatures(tmp_path):
    result = _run(tmp_path, hamming=False)
    assert result["ranking"] == "tfidf" and result["hamming_pass_share"] is None
    assert result["mean_postings_per_query"] > 0


def test_flip_noise_sets_bits_at_the_asked_rate():
    bits = np.bitwise_count(flip_noise(50_000, 0.3, np.random.default_rng(0))).mean() / 64
    assert abs(bits - round(0.3 * 256) / 256) < 0.005


@pytest.mark.parametrize("law", ["measured", "real"])
def test_in_memory_mode_writes_nothing_and_reads_the_postings_the_law_implies(tmp_path, law):
    options = RankingBenchmarkOptions(
        num_images=5000,
        words_per_image=100,
        num_words=2000,
        num_queries=3,
        in_memory=True,
        law=law,
    )
    result = run_ranking_benchmark(options, tmp_path, progress=False)
    assert result["materialised"].startswith("nothing written") and list(tmp_path.iterdir()) == []
    assert result["law"] == law
    assert 0 < result["p50_ms"] <= result["p95_ms"]
    assert 0 < result["p50_cpu_ms"] <= result["p95_cpu_ms"]
    p = law_by_rank(law, 2000)
    presence = -np.expm1(-100 * p)
    kept = presence <= 0.05  # the default stop list drops the words of df above 5 %
    expected = (100 * p[kept] * presence[kept]).sum() * 5000
    assert 0.7 * expected < result["postings_per_query"]["mean"] < 1.3 * expected


def test_an_unknown_law_is_refused():
    with pytest.raises(ValueError, match="gaussian"):
        RankingBenchmarkOptions(law="gaussian")
