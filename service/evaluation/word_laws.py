"""Word-frequency laws of synthetic indexes (`viewfinder bench ranking`): rank-frequency
curves measured on real indexes, kept as knots of `log p` against `log rank` and stretched
in rank to any vocabulary size, or Zipf's law (`law_by_rank`); and the sampler drawing word
ids from them (`word_sampler`), each word id's frequency rank a random permutation
(`word_probabilities`). Pure: arrays in, arrays out.
"""

from __future__ import annotations

from enum import Enum

import numpy as np

#: Rank-frequency law of the words of the benchmarks plus 10⁵ synthetic distractors:
#: `(rank, share of the occurrences)` knots of the 156,014 words of that 100,288-image index
#: (default tree and weighting; see the module docstring), interpolated linearly in log-log.
MEASURED_WORD_LAW = (
    (1, 4.084e-03),
    (2, 2.234e-03),
    (3, 1.935e-03),
    (5, 1.540e-03),
    (8, 1.333e-03),
    (13, 1.122e-03),
    (23, 7.211e-04),
    (38, 5.466e-04),
    (64, 3.703e-04),
    (108, 2.760e-04),
    (181, 1.983e-04),
    (305, 1.464e-04),
    (512, 1.082e-04),
    (862, 8.443e-05),
    (1449, 6.680e-05),
    (2437, 5.301e-05),
    (4099, 4.137e-05),
    (6893, 3.122e-05),
    (11594, 2.212e-05),
    (19499, 1.416e-05),
    (32794, 7.620e-06),
    (55155, 2.745e-06),
    (92763, 3.330e-07),
    (156014, 1.009e-08),
)
#: Vocabulary of that index (words with postings).
MEASURED_NUM_WORDS = 156_014

#: The same of the benchmarks plus 16,376 real photos (`bench scale --as-photos`): the
#: 424,746 words with postings of that 16,664-image index, its vocabulary trained on the
#: whole collection (9,959,507 occurrences). Far flatter: its most frequent word holds
#: 0.008 % of the occurrences (0.4 % above), and the first 50,000 words hold 52 % (93 %).
REAL_PHOTO_WORD_LAW = (
    (1, 8.334e-05),
    (2, 7.400e-05),
    (3, 6.416e-05),
    (5, 6.055e-05),
    (8, 5.623e-05),
    (13, 5.261e-05),
    (23, 4.649e-05),
    (38, 4.328e-05),
    (64, 4.036e-05),
    (108, 3.665e-05),
    (181, 3.293e-05),
    (305, 2.962e-05),
    (512, 2.671e-05),
    (862, 2.390e-05),
    (1449, 2.098e-05),
    (2437, 1.847e-05),
    (4099, 1.617e-05),
    (6893, 1.406e-05),
    (11594, 1.215e-05),
    (19499, 1.014e-05),
    (32794, 8.233e-06),
    (55155, 6.024e-06),
    (92763, 3.514e-06),
    (156014, 1.406e-06),
    (262000, 5.020e-07),
    (424746, 1.004e-07),
)
REAL_PHOTO_NUM_WORDS = 424_746


class WordLaw(str, Enum):
    """Word frequencies of a synthetic index."""

    MEASURED = "measured"  # MEASURED_WORD_LAW: the benchmarks and 10⁵ synthetic distractors
    REAL = "real"  # REAL_PHOTO_WORD_LAW: the benchmarks and 16,376 real photos
    ZIPF = "zipf"  # P(rank r) ∝ r^-s

    @property
    def num_words(self) -> int:
        """The vocabulary of the index the law was measured on (Zipf: `MEASURED`'s)."""
        return REAL_PHOTO_NUM_WORDS if self is WordLaw.REAL else MEASURED_NUM_WORDS


def law_by_rank(law: WordLaw | str, num_words: int, zipf: float = 1.0) -> np.ndarray:
    """`(num_words,) float64` word probabilities by frequency rank: a measured law's knots
    stretched in rank to `num_words` words, or Zipf's `r^-zipf`."""
    law = WordLaw(law)
    if law is WordLaw.ZIPF:
        p = 1.0 / np.arange(1, num_words + 1, dtype=np.float64) ** zipf
        return p / p.sum()
    knots = np.asarray(
        REAL_PHOTO_WORD_LAW if law is WordLaw.REAL else MEASURED_WORD_LAW, np.float64
    )
    measured_words = law.num_words
    ranks = np.arange(1, num_words + 1) * (measured_words / num_words)
    p = np.exp(
        np.interp(
            np.log(np.clip(ranks, 1, measured_words)), np.log(knots[:, 0]), np.log(knots[:, 1])
        )
    )
    return p / p.sum()


def word_sampler(probability: np.ndarray, rng: np.random.Generator):
    """A function drawing `(n,) int32` word ids with the `(num_words,)` `probability` of
    each word id."""
    cdf = np.cumsum(probability / probability.sum())

    def draw(n: int) -> np.ndarray:
        return np.minimum(np.searchsorted(cdf, rng.random(n)), cdf.size - 1).astype(np.int32)

    return draw


def word_probabilities(p: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """`(num_words,)` probability of each word id, given `p` by frequency rank: the rank
    of each word id is a random permutation."""
    out = np.empty(p.size)
    out[rng.permutation(p.size)] = p / p.sum()
    return out
