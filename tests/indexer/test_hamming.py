"""Hamming embedding: projection, per-word medians with fallback, signatures."""

from __future__ import annotations

import numpy as np
import pytest

from viewfinder.indexer.hamming import (
    SIGNATURE_BITS,
    HammingEmbedding,
    HammingOptions,
    group_medians,
    hamming_distances,
    pack_bits,
    random_projection,
    train_hamming_embedding,
)
from viewfinder.indexer.vocabulary import VocabularyOptions, VocabularyTree
from viewfinder.indexer.vocabulary_training import train_vocabulary


def _unit_rows(rng: np.random.Generator, n: int, d: int = 128) -> np.ndarray:
    x = np.abs(rng.standard_normal((n, d))).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_projection_rows_are_orthonormal_and_seeded():
    p = random_projection(128, seed=3)
    assert p.shape == (SIGNATURE_BITS, 128) and p.dtype == np.float32
    np.testing.assert_allclose(p @ p.T, np.eye(SIGNATURE_BITS), atol=1e-5)
    np.testing.assert_array_equal(p, random_projection(128, seed=3))
    assert not np.allclose(p, random_projection(128, seed=4))
    with pytest.raises(ValueError):
        random_projection(32, seed=0)


def test_pack_bits_puts_column_i_in_bit_i():
    bits = np.zeros((3, 64), bool)
    bits[0, 0] = True
    bits[1, 63] = True
    bits[2, [1, 5, 40]] = True
    np.testing.assert_array_equal(
        pack_bits(bits), np.array([1, 1 << 63, (1 << 1) | (1 << 5) | (1 << 40)], np.uint64)
    )


def test_hamming_distances_count_differing_bits():
    a = np.array([0, 0b1011, (1 << 64) - 1], np.uint64)
    b = np.array([0, 0b0001, 0], np.uint64)
    np.testing.assert_array_equal(hamming_distances(a, b), [0, 2, 64])
    assert hamming_distances(a[:, None], b[None, :]).shape == (3, 3)


@pytest.mark.parametrize("seed", range(4))
def test_group_medians_match_numpy_median_per_group(seed):
    rng = np.random.default_rng(seed)
    values = rng.uniform(-3, 5, (500, 4))
    groups = rng.integers(0, 9, 500)
    medians, counts = group_medians(values, groups, 12)
    np.testing.assert_array_equal(counts, np.bincount(groups, minlength=12))
    for g in range(12):
        members = np.sort(values[groups == g], axis=0)
        if not members.size:
            assert np.all(medians[g] == 0)
            continue
        np.testing.assert_allclose(
            medians[g], members[(members.shape[0] - 1) // 2], rtol=1e-6, atol=1e-6
        )


def test_bits_are_balanced_within_each_trained_word():
    """Thresholds at a word's medians split its training descriptors about evenly, which is
    what makes the 64 bits informative (Jégou et al. 2008, §3.1)."""
    rng = np.random.default_rng(0)
    x = _unit_rows(rng, 6000)
    words = rng.integers(0, 3, 6000)
    he = train_hamming_embedding(x, words, [np.arange(3)], HammingOptions(min_samples=10))
    signatures = he.signatures(x, words)
    for w in range(3):
        bits = np.unpackbits(
            signatures[words == w].view(np.uint8).reshape(-1, 8), axis=1, bitorder="little"
        )
        np.testing.assert_allclose(bits.mean(axis=0), 0.5, atol=0.03)


def test_sparse_words_fall_back_to_their_ancestor_then_to_the_sample():
    rng = np.random.default_rng(1)
    x = _unit_rows(rng, 300)
    # Four words; words 0, 1 share parent cell 10, words 2, 3 share parent cell 11.
    words = np.array([0] * 200 + [1] * 5 + [2] * 5 + [3] * 90)
    parents = np.array([10, 10, 11, 11])
    he = train_hamming_embedding(x, words, [parents, np.arange(4)], HammingOptions(min_samples=20))
    projected = x @ he.projection.T
    own0, _ = group_medians(projected[words == 0], np.zeros(200, np.int64), 1)
    parent01, _ = group_medians(projected[words <= 1], np.zeros(205, np.int64), 1)
    parent23, _ = group_medians(projected[words >= 2], np.zeros(95, np.int64), 1)
    own3, _ = group_medians(projected[words == 3], np.zeros(90, np.int64), 1)
    f16 = dict(rtol=1e-3, atol=1e-4)  # medians are kept at float16 precision
    np.testing.assert_allclose(he.medians[0], own0[0], **f16)
    np.testing.assert_allclose(he.medians[1], parent01[0], **f16)  # 5 samples: its parent's
    np.testing.assert_allclose(he.medians[2], parent23[0], **f16)
    np.testing.assert_allclose(he.medians[3], own3[0], **f16)
    # A word with no sample anywhere near takes the whole sample's medians.
    lonely = train_hamming_embedding(
        x, np.zeros(300, np.int64), [np.array([0, 1])], HammingOptions(min_samples=20)
    )
    np.testing.assert_allclose(lonely.medians[1], np.median(projected, axis=0), **f16)


def test_near_duplicates_have_close_signatures_and_strangers_do_not():
    rng = np.random.default_rng(2)
    x = _unit_rows(rng, 4000)
    words = np.zeros(4000, np.int64)
    he = train_hamming_embedding(x, words, [np.zeros(1, np.int64)])
    noisy = np.abs(x + rng.normal(0, 0.01, x.shape)).astype(np.float32)
    noisy /= np.linalg.norm(noisy, axis=1, keepdims=True)
    same = hamming_distances(he.signatures(x, words), he.signatures(noisy, words))
    other = hamming_distances(he.signatures(x, words), he.signatures(np.roll(x, 1, axis=0), words))
    assert np.median(same) <= 8 and np.median(other) >= 24


def test_round_trip_and_checks():
    rng = np.random.default_rng(3)
    x = _unit_rows(rng, 500)
    words = rng.integers(0, 5, 500)
    he = train_hamming_embedding(x, words, [np.arange(5)], HammingOptions(min_samples=5, seed=9))
    back = HammingEmbedding.from_bytes(he.to_bytes())
    np.testing.assert_array_equal(back.projection, he.projection)
    np.testing.assert_array_equal(back.medians, he.medians)  # trained as float16, stored as such
    np.testing.assert_array_equal(back.signatures(x, words), he.signatures(x, words))
    with pytest.raises(ValueError):
        he.signatures(x[:, :64], words)
    with pytest.raises(ValueError):
        he.signatures(x, words[:10])
    with pytest.raises(ValueError):
        HammingOptions(min_samples=0)


def test_a_tree_trains_and_serialises_its_embedding():
    rng = np.random.default_rng(4)
    x = _unit_rows(rng, 3000)
    tree = train_vocabulary(x, VocabularyOptions(branching=4, depth=3, seed=1))
    assert tree.hamming is None and tree.signatures(x, tree.quantize(x)) is None
    tree = tree.with_hamming(x, HammingOptions(min_samples=8))
    assert tree.hamming is not None and tree.hamming.num_words == tree.num_words
    words = tree.quantize(x)
    signatures = tree.signatures(x, words)
    assert signatures.dtype == np.uint64 and signatures.shape == (3000,)
    back = VocabularyTree.from_bytes(tree.to_bytes())
    assert back.hamming is not None
    np.testing.assert_array_equal(back.signatures(x, words), signatures)
