"""Tentative matches from shared visual words: pairing, the multiplicity rule, edge cases."""

from __future__ import annotations

import numpy as np
import pytest

from viewfinder.service.search.matching import MatchingOptions, tentative_matches


def _reference(
    query_words: np.ndarray, db_words: np.ndarray, max_multiplicity: int
) -> set[tuple[int, int]]:
    """Brute-force pairs under the documented rule."""
    pairs = set()
    for word in set(query_words.tolist()) & set(db_words.tolist()):
        qs = np.flatnonzero(query_words == word)
        ds = np.flatnonzero(db_words == word)
        if len(qs) <= max_multiplicity and len(ds) <= max_multiplicity:
            pairs.update((int(q), int(d)) for q in qs for d in ds)
    return pairs


def test_unique_words_pair_one_to_one() -> None:
    query_words = np.array([5, 9, 2, 7], dtype=np.int32)
    db_words = np.array([7, 1, 5, 3, 2], dtype=np.int32)
    matches = tentative_matches(query_words, db_words)
    assert matches.dtype == np.int32 and matches.shape == (3, 2)
    # Ordered by word id: 2, 5, 7.
    assert matches.tolist() == [[2, 4], [0, 2], [3, 0]]
    assert np.all(query_words[matches[:, 0]] == db_words[matches[:, 1]])


def test_multiplicity_rule_forms_all_pairs_or_none() -> None:
    # Word 1: 3× in the query, 2× in the db → 6 pairs. Word 2: 4× in the query → none.
    # Word 3: 1× in the query, 4× in the db → none. Word 4: 1× each → 1 pair.
    query_words = np.array([1, 2, 1, 2, 2, 1, 2, 3, 4], dtype=np.int32)
    db_words = np.array([2, 1, 3, 3, 3, 3, 1, 4], dtype=np.int32)
    matches = tentative_matches(query_words, db_words, MatchingOptions(max_multiplicity=3))
    assert {tuple(m) for m in matches.tolist()} == {
        (0, 1),
        (0, 6),
        (2, 1),
        (2, 6),
        (5, 1),
        (5, 6),
        (8, 7),
    }
    # Row-major within a word: query index, then db index.
    assert matches[:6].tolist() == [[0, 1], [0, 6], [2, 1], [2, 6], [5, 1], [5, 6]]

    relaxed = tentative_matches(query_words, db_words, MatchingOptions(max_multiplicity=4))
    assert len(relaxed) == 6 + 4 * 1 + 4 + 1


def test_matches_brute_force_reference() -> None:
    rng = np.random.default_rng(3)
    query_words = rng.integers(0, 60, 300).astype(np.int32)
    db_words = rng.integers(0, 60, 250).astype(np.int32)
    for max_multiplicity in (1, 3, 6):
        matches = tentative_matches(query_words, db_words, MatchingOptions(max_multiplicity))
        pairs = {tuple(m) for m in matches.tolist()}
        assert len(pairs) == len(matches)
        assert pairs == _reference(query_words, db_words, max_multiplicity)


@pytest.mark.parametrize(
    ("query_words", "db_words"),
    [([], []), ([1, 2, 3], []), ([], [1, 2]), ([1, 2, 3], [4, 5, 6])],
)
def test_empty_or_disjoint_inputs(query_words: list[int], db_words: list[int]) -> None:
    matches = tentative_matches(np.array(query_words, np.int32), np.array(db_words, np.int32))
    assert matches.shape == (0, 2) and matches.dtype == np.int32


def test_invalid_multiplicity_is_misuse() -> None:
    with pytest.raises(ValueError):
        MatchingOptions(max_multiplicity=0)
