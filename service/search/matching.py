"""Tentative correspondences between two images formed by shared visual words.

Two keypoints correspond tentatively when they were quantised to the same visual word
(Sivic & Zisserman, "Video Google", ICCV 2003; Philbin et al., "Object retrieval with
large vocabularies and fast spatial matching", CVPR 2007, §4). A word that occurs `n_q`
times in the query and `n_d` times in the database image yields all `n_q × n_d` pairs.
Bursty words (repeated texture, Jégou et al., CVPR 2009) would flood the verifier with
pairs that are mostly wrong, so a word occurring more than
`MatchingOptions.max_multiplicity` times in *either* image yields no pairs at all.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class MatchingOptions:
    """Options of `tentative_matches`."""

    # A shared word forms pairs only if it occurs at most this often in the query and at
    # most this often in the database image; occurrences per image.
    max_multiplicity: int = 3

    def __post_init__(self) -> None:
        if self.max_multiplicity < 1:
            raise ValueError(f"max_multiplicity must be >= 1, got {self.max_multiplicity}")


def _group(words: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Group keypoint indices by word.

    Returns `(order, unique_words, starts, counts)`: `order` sorts `words` stably, and
    `order[starts[i] : starts[i] + counts[i]]` are the keypoints of `unique_words[i]`.
    """
    order = np.argsort(words, kind="stable")
    unique_words, starts, counts = np.unique(words[order], return_index=True, return_counts=True)
    return order, unique_words, starts, counts


def tentative_matches(
    query_words: np.ndarray,
    db_words: np.ndarray,
    options: MatchingOptions = MatchingOptions(),
) -> np.ndarray:
    """Pair the keypoints of two images that share a visual word.

    For every word `w` present in both images with `n_q(w) <= max_multiplicity` and
    `n_d(w) <= max_multiplicity`, all `n_q(w) × n_d(w)` pairs are formed; other words
    form none. Vectorised: both word lists are sorted once and the pairs are generated
    with index arithmetic, without a Python loop over words.

    `query_words` `(N,)` and `db_words` `(M,)` integer are the visual words of the query's
    and the database image's keypoints; `options` holds the multiplicity rule. Returns
    `(K, 2) int32` rows `(query_index, db_index)`, ordered by word id, then query index, then
    database index; `K = 0` when the images share no usable word (including when either
    input is empty).
    """
    query_words = np.asarray(query_words).ravel()
    db_words = np.asarray(db_words).ravel()
    if query_words.size == 0 or db_words.size == 0:
        return np.empty((0, 2), dtype=np.int32)

    q_order, q_unique, q_starts, q_counts = _group(query_words)
    d_order, d_unique, d_starts, d_counts = _group(db_words)
    _, qi, di = np.intersect1d(q_unique, d_unique, assume_unique=True, return_indices=True)
    keep = (q_counts[qi] <= options.max_multiplicity) & (d_counts[di] <= options.max_multiplicity)
    qi, di = qi[keep], di[keep]
    if qi.size == 0:
        return np.empty((0, 2), dtype=np.int32)

    n_q = q_counts[qi]
    n_d = d_counts[di]
    pairs_per_word = n_q * n_d
    num_pairs = int(pairs_per_word.sum())
    word = np.repeat(np.arange(qi.size), pairs_per_word)
    # Position of each pair inside its word's n_q × n_d block, row-major.
    block_starts = np.cumsum(pairs_per_word) - pairs_per_word
    local = np.arange(num_pairs) - block_starts[word]
    row, col = np.divmod(local, n_d[word])

    matches = np.empty((num_pairs, 2), dtype=np.int32)
    matches[:, 0] = q_order[q_starts[qi][word] + row]
    matches[:, 1] = d_order[d_starts[di][word] + col]
    return matches
