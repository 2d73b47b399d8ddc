"""Word-frequency laws of synthetic indexes: measured curves stretched to a vocabulary,
Zipf's law, and the samplers that draw word ids from them."""

from __future__ import annotations

import numpy as np
import pytest

from viewfinder.service.evaluation.word_laws import (
    MEASURED_NUM_WORDS,
    REAL_PHOTO_NUM_WORDS,
    WordLaw,
    law_by_rank,
    word_probabilities,
    word_sampler,
)


def test_zipf_words_are_heavy_tailed():
    rng = np.random.default_rng(0)
    draw = word_sampler(word_probabilities(law_by_rank("zipf", 1000, 1.0), rng), rng)
    words = draw(20000)
    assert words.min() >= 0 and words.max() < 1000
    counts = np.sort(np.bincount(words, minlength=1000))[::-1]
    assert counts[0] > 20 * counts[100]


def test_the_measured_law_is_flat_at_the_head_and_cut_off_at_the_tail():
    p = law_by_rank("measured", MEASURED_NUM_WORDS)
    assert p.sum() == pytest.approx(1.0) and np.all(np.diff(p) <= 0)
    assert 0.45 < np.log(p[9] / p[9999]) / np.log(1000) < 0.6  # local exponent ≈ 0.5 to rank 10^4
    assert p[:50_000].sum() > 0.9


def test_the_real_photo_law_is_flatter_than_the_synthetic_one():
    real = law_by_rank(WordLaw.REAL, REAL_PHOTO_NUM_WORDS)
    assert real.sum() == pytest.approx(1.0) and np.all(np.diff(real) <= 0)
    assert WordLaw("real").num_words == REAL_PHOTO_NUM_WORDS
    assert WordLaw("zipf").num_words == MEASURED_NUM_WORDS
    # Stretched to the same vocabulary, the real photos' words are far less concentrated,
    # so a query of the same length reads far fewer postings (∝ Σ p²).
    synthetic = law_by_rank("measured", REAL_PHOTO_NUM_WORDS)
    assert real[0] < synthetic[0] / 10
    assert 0.45 < real[:50_000].sum() < 0.6
    assert (real**2).sum() < (synthetic**2).sum() / 4


def test_zipf_by_rank_follows_its_exponent():
    p = law_by_rank("zipf", 1000, zipf=2.0)
    assert p.sum() == pytest.approx(1.0)
    assert p[0] / p[9] == pytest.approx(100.0)
