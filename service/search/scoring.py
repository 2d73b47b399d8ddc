"""tf-idf scoring of database images against a query, over posting arrays.

Scores follow Nistér & Stewénius (CVPR 2006, §4): query and database vectors are
weighted by `f(tf)·idf` and normalised; with the L2 norm the score is their cosine, with
the L1 norm it is `Σ_w min(q_w, d_w)` (= 1 − ‖q − d‖₁ / 2 for unit-L1 vectors, their
eq. 5 up to an affine map). Both sides use the idf vector the index froze at its last
`prepare` (stop words weigh 0 there), so a score is exact between prepares. The cost is the
summed length of the postings of the query's weighted words.

With Hamming embedding (Jégou, Douze & Schmid, ECCV 2008, §3) the postings carry a 64-bit
signature per occurrence and `hamming_scoring.hamming_scores` replaces `score_postings`: a
query feature and a database feature vote only when they share the word and their
signatures differ in at most `hamming_threshold` bits, with weight `idf² · exp(−h²/σ²)`
(Jégou et al., IJCV 2010, §4); with `burstiness`, the votes of one query feature in one
image are divided by the square root of their number (intra-image burstiness, Jégou, Douze
& Schmid, CVPR 2009, §4.1), and with `inter_burstiness` one of a vote's two idf factors
becomes the query feature's own, `ln(N / n)` for a feature that votes in `n` of the `N`
images (inter-image burstiness, same paper, §4.2: a feature matching everywhere is as weak
as a frequent word). With `database_burstiness` a database feature that several query
features pass with is damped in the same way, and with `weak_geometry` an image scores only
its votes that agree on one angle and scale difference (weak geometric consistency, Jégou,
Douze & Schmid, ECCV 2008, §5). Scores are normalised by the images' and the query's L2
norms, as in tf-idf, and `tfidf_weight` times the tf-idf cosine is added in the same pass
(see `ScoringOptions`).
`within_budget` caps a query's cost: past `max_postings`, its most frequent words are left
out.

Pure: arrays in, arrays out; reading the postings is the caller's.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import Enum
from typing import Protocol

import numpy as np

from viewfinder.indexer.weighting import WeightingOptions, bag_of_words, term_weights
from viewfinder.service.search.weak_geometry import GeometricVotes, WeakGeometryOptions


class Norm(str, Enum):
    """Vector normalisation and matching score of the bag-of-words ranking."""

    L1 = "l1"
    L2 = "l2"


class DatabaseBurstiness(str, Enum):
    """How the votes of one database feature for several query features count
    (`ScoringOptions.database_burstiness`)."""

    NONE = "none"  # every passing pair votes
    SQRT = "sqrt"  # a database feature's k votes are each divided by √k
    BEST = "best"  # a database feature votes once, for its nearest query feature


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
    # Inter-image burstiness: a query feature that votes in n of the N images weighs
    # log(N / n) instead of its word's idf in one of its votes' two idf factors.
    inter_burstiness: bool = True
    # Database-side burstiness: a database feature that several query features of its word
    # pass the Hamming test with (text, repeated patterns) has its votes damped.
    database_burstiness: DatabaseBurstiness = DatabaseBurstiness.SQRT
    # Weak geometric consistency of the Hamming votes (`weak_geometry`), when the postings
    # and the query carry each feature's angle and scale.
    weak_geometry: bool = True
    geometry: WeakGeometryOptions = WeakGeometryOptions()
    # With Hamming embedding, this much of the tf-idf cosine is added to each score: it keeps
    # the weak evidence of a strongly distorted view whose descriptors all fail the Hamming
    # test. Weak geometric consistency does not filter it, so it stays small.
    tfidf_weight: float = 0.03
    # Multiple assignment of the query's descriptors, with Hamming embedding: each also votes
    # in up to this many − 1 sibling leaves no farther than `assignment_ratio` times its own
    # word's centre, so that a match the fine vocabulary split between neighbouring leaves
    # still votes, and the Hamming test drops the extra pairs that are not matches (1: its
    # own leaf only). Plain tf-idf, which has no such test, ranks with each descriptor's own
    # word; so does a query by an indexed image, which has no descriptors.
    multiple_assignment: int = 3
    assignment_ratio: float = 1.2
    # A cap on a query's cost: it reads the postings of its rarest words only, as many as
    # add up to at most this many postings (0: every weighted word). Reached only past
    # about 2.5·10⁵ images (a real photo reads about 12 postings per indexed image).
    max_postings: int = 3_000_000
    # Each image's score divided by its hub factor, measured at `prepare` (`hubness`):
    # photos of text and repeated patterns, which score high against every query, lose.
    hubness: bool = True

    @property
    def ranking(self) -> RankingMode:
        """`hamming` as the mode the CLI and the HTTP API name."""
        return RankingMode.HAMMING if self.hamming else RankingMode.TFIDF

    def with_ranking(self, ranking: RankingMode | str) -> ScoringOptions:
        """These options with `hamming` set from a `RankingMode` (or its value)."""
        return replace(self, hamming=RankingMode(ranking) is RankingMode.HAMMING)

    def __post_init__(self) -> None:
        object.__setattr__(self, "norm", Norm(self.norm))
        object.__setattr__(
            self, "database_burstiness", DatabaseBurstiness(self.database_burstiness)
        )
        if not 0 <= self.hamming_threshold <= 64:
            raise ValueError(f"hamming_threshold must be in 0..64, got {self.hamming_threshold}")
        if not self.hamming_sigma > 0:
            raise ValueError(f"hamming_sigma must be positive, got {self.hamming_sigma}")
        if not self.tfidf_weight >= 0:
            raise ValueError(f"tfidf_weight must be non-negative, got {self.tfidf_weight}")
        if self.multiple_assignment < 1 or not self.assignment_ratio >= 1:
            raise ValueError(
                "multiple_assignment must be at least 1 and assignment_ratio at least 1"
            )
        if self.max_postings < 0:
            raise ValueError(f"max_postings must be non-negative, got {self.max_postings}")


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
    # With weak geometric consistency: the ranking's votes and their geometry
    # (`weak_geometry.GeometricVotes`), for the pre-verification vote.
    votes: GeometricVotes | None = None

    @classmethod
    def empty(cls, num_postings: int = 0) -> Ranking:
        return cls(np.zeros(0, np.int64), np.zeros(0), num_postings)


def query_vector(
    query_words: np.ndarray, idf_of_word: np.ndarray, weighting: WeightingOptions, norm: Norm
) -> QueryVector:
    """The normalised query vector of `(N,)` visual words under the `(num_words,)` idf."""
    words, tf = bag_of_words(query_words)
    word_idf = np.asarray(idf_of_word, np.float64)[words] if words.size else np.zeros(0)
    q = term_weights(tf, weighting) * word_idf
    keep = q > 0
    words, word_idf, q = words[keep], word_idf[keep], q[keep]
    total = np.abs(q).sum() if Norm(norm) is Norm.L1 else np.sqrt((q * q).sum())
    return QueryVector(words, word_idf, q / total if total > 0 else q)


def within_budget(query: QueryVector, num_images: int, max_postings: int) -> QueryVector:
    """`query` without its most frequent words, so that the postings it reads add up to at
    most `max_postings`; every word when `max_postings` is 0.

    A word's postings are its df, `num_images · e^(−idf)` under the frozen idf (`ln(N / df)`).
    Words are kept rarest first: the frequent words a budget drops weigh least (`idf²`);
    it is a stop list decided per query by its cost.
    """
    if not max_postings or not query.words.size:
        return query
    df = num_images * np.exp(-query.idf)
    if df.sum() <= max_postings:
        return query
    order = np.argsort(-query.idf, kind="stable")
    keep = np.zeros(query.words.size, bool)
    keep[order[np.cumsum(df[order]) <= max_postings]] = True
    return QueryVector(query.words[keep], query.idf[keep], query.weights[keep])


class PostingArrays(Protocol):
    """The postings of a query's words as flat arrays (as
    `viewfinder.storage.inverted_file.Postings` holds them): `word_index` `(P,) int`
    (into `QueryVector.words`), `image_pks` `(P,) int`, `tfs` `(P,) uint16`, and
    `signatures` `(Σ tfs,) uint64` and `geometry` `(Σ tfs,) uint16` (angle and scale
    codes, `viewfinder.indexer.keypoint_geometry`) occurrence by occurrence (or None)."""

    @property
    def word_index(self) -> np.ndarray: ...
    @property
    def image_pks(self) -> np.ndarray: ...
    @property
    def tfs(self) -> np.ndarray: ...
    @property
    def signatures(self) -> np.ndarray | None: ...
    @property
    def geometry(self) -> np.ndarray | None: ...


@dataclass(frozen=True)
class ImageWeights:
    """What scoring needs of every indexed image, by pk: its norms `(num_pks,) float64`
    (L1 or L2, matching the ranking's norm) and whether it is `alive` `(num_pks,) bool`.
    Postings of pks past `num_pks` are ignored."""

    norms: np.ndarray
    alive: np.ndarray


def score_postings(
    query: QueryVector,
    postings: PostingArrays,
    images: ImageWeights,
    weighting: WeightingOptions,
    norm: Norm,
) -> np.ndarray:
    """tf-idf scores of every image from the postings of the query's words, under `norm`
    (`images.norms` must be of the same norm). Returns `(num_pks,) float64`, zero for dead
    images."""
    alive, norms = images.alive, images.norms
    size = alive.size
    word_index, image_pks, tfs = postings.word_index, postings.image_pks, postings.tfs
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
        db_weight = np.divide(
            db_weight, image_norms, out=np.zeros_like(db_weight), where=image_norms > 0
        )
        scores = np.bincount(
            image_pks, np.minimum(query.weights[word_index], db_weight), minlength=size
        )
    return np.where(alive, scores[:size], 0.0)


def feature_word_positions(query: QueryVector, feature_words: np.ndarray) -> np.ndarray:
    """`(N,) int64`: each feature's position in `query.words`, −1 when its word is not
    weighted (not in `query.words`)."""
    feature_words = np.asarray(feature_words, np.int64)
    if not query.words.size:
        return np.full(feature_words.size, -1, np.int64)
    position = np.minimum(np.searchsorted(query.words, feature_words), query.words.size - 1)
    return np.where(query.words[position] == feature_words, position, -1)


def top_candidates(scores: np.ndarray, k: int, num_postings: int) -> Ranking:
    """The `k` best-scoring images with a positive score, best first, ties by pk: of the
    images tied with the `k`-th score, the lowest pks (whatever order the partition left
    them in), so that the choice is the same however the images are split."""
    k = min(k, int(np.count_nonzero(scores > 0)))
    if k <= 0:
        return Ranking.empty(num_postings)
    top = np.argpartition(-scores, k - 1)[:k]
    kth = scores[top].min()
    if np.count_nonzero(scores == kth) > np.count_nonzero(scores[top] == kth):
        above = np.flatnonzero(scores > kth)
        top = np.concatenate([above, np.flatnonzero(scores == kth)[: k - above.size]])
    top = top[np.lexsort((top, -scores[top]))]
    return Ranking(top.astype(np.int64), scores[top], num_postings)
