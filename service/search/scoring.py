"""tf-idf scoring of database images against a query, over posting arrays.

Scores follow Nistér & Stewénius (CVPR 2006, §4): query and database vectors are
weighted by `f(tf)·idf` and normalised; with the L2 norm the score is their cosine, with
the L1 norm it is `Σ_w min(q_w, d_w)` (= 1 − ‖q − d‖₁ / 2 for unit-L1 vectors, their
eq. 5 up to an affine map). Both sides use the idf vector the index froze at its last
`prepare` (stop words weigh 0 there), so a score is exact between prepares. The cost is the
summed length of the postings of the query's weighted words.

Pure: arrays in, arrays out; reading the postings is the caller's.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np

from viewfinder.indexer.weighting import WeightingOptions, bag_of_words, term_weights


class Norm(str, Enum):
    """Vector normalisation and matching score of the bag-of-words ranking."""

    L1 = "l1"
    L2 = "l2"


@dataclass(frozen=True)
class ScoringOptions:
    """Bag-of-words ranking settings."""

    norm: Norm = Norm.L2  # l2: cosine; l1: Σ min of L1-normalised vectors


@dataclass(frozen=True)
class QueryVector:
    """A query's weighted words: distinct `words` `(W,) int64`, their idf `(W,) float64`
    and normalised weights `(W,) float64`; words of weight 0 (stop words, words no image
    had at `prepare`) are left out, since they score nothing."""

    words: np.ndarray
    idf: np.ndarray
    weights: np.ndarray


@dataclass(frozen=True)
class Ranking:
    """Top candidates: internal image pks `(K,) int64` and scores `(K,) float64`, best first."""

    pks: np.ndarray
    scores: np.ndarray
    num_postings: int  # postings read (the cost of the query)

    @classmethod
    def empty(cls, num_postings: int = 0) -> Ranking:
        return cls(np.zeros(0, np.int64), np.zeros(0), num_postings)


def query_vector(query_words: np.ndarray, idf_of_word: np.ndarray, weighting: WeightingOptions,
                 norm: Norm) -> QueryVector:
    """The normalised query vector of `(N,)` visual words under the `(num_words,)` idf."""
    words, tf = bag_of_words(query_words)
    word_idf = np.asarray(idf_of_word, np.float64)[words] if words.size else np.zeros(0)
    q = term_weights(tf, weighting) * word_idf
    keep = q > 0
    words, word_idf, q = words[keep], word_idf[keep], q[keep]
    total = np.abs(q).sum() if Norm(norm) is Norm.L1 else np.sqrt((q * q).sum())
    return QueryVector(words, word_idf, q / total if total > 0 else q)


def score_postings(query: QueryVector, word_index: np.ndarray, image_pks: np.ndarray, tfs: np.ndarray,
                   norms: np.ndarray, alive: np.ndarray, weighting: WeightingOptions,
                   norm: Norm) -> np.ndarray:
    """Scores of every image from the postings of the query's words.

    `word_index`, `image_pks`, `tfs` `(P,)` are the postings (see `read_postings`;
    `word_index` points into `query.words`); `norms` `(num_pks,)` are the images' L1 or L2
    norms (matching `norm`) and `alive` `(num_pks,) bool`. Pks past `num_pks` are ignored.
    Returns `(num_pks,) float64`, zero for dead images.
    """
    size = alive.size
    inside = image_pks < size
    if not inside.all():
        word_index, image_pks, tfs = word_index[inside], image_pks[inside], tfs[inside]
    db_weight = query.idf[word_index] * term_weights(tfs, weighting)
    norm = Norm(norm)
    if norm is Norm.L2:
        scores = np.bincount(image_pks, query.weights[word_index] * db_weight, minlength=size)
        scores = np.divide(scores, norms, out=np.zeros(size), where=norms > 0)
    else:
        image_norms = norms[image_pks]
        db_weight = np.divide(db_weight, image_norms, out=np.zeros_like(db_weight), where=image_norms > 0)
        scores = np.bincount(image_pks, np.minimum(query.weights[word_index], db_weight), minlength=size)
    return np.where(alive, scores[:size], 0.0)


def top_candidates(scores: np.ndarray, k: int, num_postings: int) -> Ranking:
    """The `k` best-scoring images with a positive score, best first, ties by pk."""
    k = min(k, int(np.count_nonzero(scores > 0)))
    if k <= 0:
        return Ranking.empty(num_postings)
    top = np.argpartition(-scores, k - 1)[:k]
    top = top[np.lexsort((top, -scores[top]))]
    return Ranking(top.astype(np.int64), scores[top], num_postings)
