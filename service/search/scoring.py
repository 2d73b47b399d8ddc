"""tf-idf scoring of database images against a query, over posting arrays.

Scores follow Nistér & Stewénius (CVPR 2006, §4): query and database vectors are
weighted by `f(tf)·idf` and normalised; with the L2 norm the score is their cosine, with
the L1 norm it is `Σ_w min(q_w, d_w)` (= 1 − ‖q − d‖₁ / 2 for unit-L1 vectors, their
eq. 5 up to an affine map). Both sides use the idf vector the index froze at its last
`prepare` (stop words weigh 0 there), so a score is exact between prepares. The cost is the
summed length of the postings of the query's weighted words.

With Hamming embedding (Jégou, Douze & Schmid, ECCV 2008, §3) the postings carry a 64-bit
signature per occurrence and `score_hamming` replaces `score_postings`: a query feature
and a database feature vote only when they share the word and their signatures differ in
at most `hamming_threshold` bits, with weight `idf² · exp(−h²/σ²)` (Jégou et al., IJCV
2010, §4); with `burstiness`, the votes of one query feature in one image are divided by
the square root of their number (intra-image burstiness, Jégou, Douze & Schmid, CVPR 2009,
§4.1). Scores are normalised by the images' and the query's L2 norms, as in tf-idf, and
`tfidf_weight` times the tf-idf cosine is added (see `ScoringOptions`).

Pure: arrays in, arrays out; reading the postings is the caller's.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import Enum

import numpy as np

from viewfinder.indexer.hamming import hamming_distances
from viewfinder.indexer.weighting import WeightingOptions, bag_of_words, term_weights


class Norm(str, Enum):
    """Vector normalisation and matching score of the bag-of-words ranking."""

    L1 = "l1"
    L2 = "l2"


class RankingMode(str, Enum):
    """How the bag-of-words stage scores images (`ScoringOptions.hamming`)."""

    HAMMING = "hamming"  # Hamming embedding, when the postings carry signatures
    TFIDF = "tfidf"  # plain tf-idf


@dataclass(frozen=True)
class ScoringOptions:
    """Bag-of-words ranking settings."""

    norm: Norm = Norm.L2  # l2: cosine; l1: Σ min of L1-normalised vectors
    # Hamming embedding, when the index's postings carry signatures (and the norm is l2).
    hamming: bool = True
    hamming_threshold: int = 24  # bits (of 64) two features of a word may differ in and still vote
    hamming_sigma: float = 16.0  # σ of the vote weight exp(−h²/σ²)
    burstiness: bool = True  # a query feature's votes in one image count √n, not n
    # With Hamming embedding, this much of the tf-idf cosine is added to each score: it keeps
    # the weak evidence of a strongly distorted view whose descriptors all fail the Hamming
    # test (oxford-affine's 50–60° viewpoint pairs, which no verifier can confirm either).
    tfidf_weight: float = 0.1

    @property
    def ranking(self) -> RankingMode:
        """`hamming` as the mode the CLI and the HTTP API name."""
        return RankingMode.HAMMING if self.hamming else RankingMode.TFIDF

    def with_ranking(self, ranking: RankingMode | str) -> ScoringOptions:
        """These options with `hamming` set from a `RankingMode` (or its value)."""
        return replace(self, hamming=RankingMode(ranking) is RankingMode.HAMMING)

    def __post_init__(self) -> None:
        object.__setattr__(self, "norm", Norm(self.norm))
        if not 0 <= self.hamming_threshold <= 64:
            raise ValueError(f"hamming_threshold must be in 0..64, got {self.hamming_threshold}")
        if not self.hamming_sigma > 0:
            raise ValueError(f"hamming_sigma must be positive, got {self.hamming_sigma}")
        if not self.tfidf_weight >= 0:
            raise ValueError(f"tfidf_weight must be non-negative, got {self.tfidf_weight}")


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


def score_hamming(query: QueryVector, feature_words: np.ndarray, feature_signatures: np.ndarray,
                  word_index: np.ndarray, image_pks: np.ndarray, tfs: np.ndarray, signatures: np.ndarray,
                  norms: np.ndarray, alive: np.ndarray, weighting: WeightingOptions,
                  options: ScoringOptions = ScoringOptions()) -> np.ndarray:
    """Hamming-embedding scores of every image (see the module docstring).

    `feature_words` `(N,) int` is each query feature's position in `query.words` (−1 for a
    feature whose word is not weighted) and `feature_signatures` `(N,) uint64` its
    signature; `word_index`, `image_pks`, `tfs` `(P,)` and `signatures` `(Σ tfs,) uint64`
    are the postings (see `read_postings`); `norms` `(num_pks,)` are the images' L2 norms
    and `alive` `(num_pks,) bool`. Returns `(num_pks,) float64`, zero for dead images.

    Cost: one XOR and popcount per (query feature, database occurrence) pair of a word.
    """
    size = alive.size
    occurrence_pk = np.repeat(np.asarray(image_pks, np.int64), tfs)
    occurrence_word = np.repeat(np.asarray(word_index, np.int64), tfs)
    inside = occurrence_pk < size
    inside[inside] = alive[occurrence_pk[inside]]
    occurrence_pk, occurrence_word = occurrence_pk[inside], occurrence_word[inside]
    occurrence_signature = np.asarray(signatures, np.uint64)[inside]
    occurrence_posting = np.repeat(np.arange(len(tfs)), tfs)[inside]
    # Query features grouped by word.
    feature_words = np.asarray(feature_words, np.int64)
    valid = np.flatnonzero(feature_words >= 0)
    by_word = valid[np.argsort(feature_words[valid], kind="stable")]
    per_word = np.bincount(feature_words[valid], minlength=query.words.size)
    word_start = np.cumsum(per_word) - per_word
    # Every (occurrence, query feature of its word) pair, occurrence by occurrence.
    fan = per_word[occurrence_word]
    total = int(fan.sum())
    if total == 0:
        return np.zeros(size)
    pair_occurrence = np.repeat(np.arange(fan.size), fan)
    within = np.arange(total) - np.repeat(np.cumsum(fan) - fan, fan)
    pair_feature = by_word[np.repeat(word_start[occurrence_word], fan) + within]
    distance = hamming_distances(occurrence_signature[pair_occurrence],
                                 np.asarray(feature_signatures, np.uint64)[pair_feature])
    close = distance <= options.hamming_threshold
    pair_occurrence, within, distance = pair_occurrence[close], within[close], distance[close]
    word = occurrence_word[pair_occurrence]
    vote = query.idf[word] ** 2 * np.exp(-(distance.astype(np.float64) / options.hamming_sigma) ** 2)
    pair_pk = occurrence_pk[pair_occurrence]
    if options.burstiness:
        # One group per (posting, query feature): the matches of a query feature in one image.
        posting = occurrence_posting[pair_occurrence]
        group = posting * (int(per_word.max()) + 1) + within
        _, inverse, counts = np.unique(group, return_inverse=True, return_counts=True)
        vote = vote / np.sqrt(counts[inverse])
    scores = np.bincount(pair_pk, vote, minlength=size)[:size]
    query_tf = np.bincount(feature_words[valid], minlength=query.words.size)
    query_norm = float(np.sqrt(((term_weights(query_tf, weighting) * query.idf) ** 2).sum()))
    denominator = norms * query_norm
    return np.divide(scores, denominator, out=np.zeros(size), where=(denominator > 0) & alive)


def feature_word_positions(query: QueryVector, feature_words: np.ndarray) -> np.ndarray:
    """`(N,) int64`: each feature's position in `query.words`, −1 when its word is not
    weighted (not in `query.words`)."""
    feature_words = np.asarray(feature_words, np.int64)
    if not query.words.size:
        return np.full(feature_words.size, -1, np.int64)
    position = np.minimum(np.searchsorted(query.words, feature_words), query.words.size - 1)
    return np.where(query.words[position] == feature_words, position, -1)


def top_candidates(scores: np.ndarray, k: int, num_postings: int) -> Ranking:
    """The `k` best-scoring images with a positive score, best first, ties by pk."""
    k = min(k, int(np.count_nonzero(scores > 0)))
    if k <= 0:
        return Ranking.empty(num_postings)
    top = np.argpartition(-scores, k - 1)[:k]
    top = top[np.lexsort((top, -scores[top]))]
    return Ranking(top.astype(np.int64), scores[top], num_postings)
