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
§4.1), and with `inter_burstiness` one of a vote's two idf factors becomes the query
feature's own, `ln(N / n)` for a feature that votes in `n` of the `N` images (inter-image
burstiness, same paper, §4.2: a feature matching everywhere is as weak as a frequent word).
Scores are normalised by the images' and the query's L2 norms, as in tf-idf, and
`tfidf_weight` times the tf-idf cosine is added in the same pass (see `ScoringOptions`).
`within_budget` caps a query's cost: past `max_postings`, its most frequent words are left
out.

Pure: arrays in, arrays out; reading the postings is the caller's.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import Enum

import numpy as np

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
    # Inter-image burstiness: a query feature that votes in n of the N images weighs
    # log(N / n) instead of its word's idf in one of its votes' two idf factors.
    inter_burstiness: bool = True
    # With Hamming embedding, this much of the tf-idf cosine is added to each score: it keeps
    # the weak evidence of a strongly distorted view whose descriptors all fail the Hamming
    # test (oxford-affine's 50–60° viewpoint pairs, which no verifier can confirm either).
    tfidf_weight: float = 0.1
    # Multiple assignment of the query's descriptors: each also votes in up to this many − 1
    # sibling leaves no farther than `assignment_ratio` times its own word's centre.
    multiple_assignment: int = 1
    assignment_ratio: float = 1.2
    # A cap on a query's cost: it reads the postings of its rarest words only, as many as
    # add up to at most this many postings (0: every weighted word). Reached only past
    # about 2.5·10⁵ images (a real photo reads about 12 postings per indexed image).
    max_postings: int = 3_000_000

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


def score_postings(
    query: QueryVector,
    word_index: np.ndarray,
    image_pks: np.ndarray,
    tfs: np.ndarray,
    norms: np.ndarray,
    alive: np.ndarray,
    weighting: WeightingOptions,
    norm: Norm,
) -> np.ndarray:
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
        db_weight = np.divide(
            db_weight, image_norms, out=np.zeros_like(db_weight), where=image_norms > 0
        )
        scores = np.bincount(
            image_pks, np.minimum(query.weights[word_index], db_weight), minlength=size
        )
    return np.where(alive, scores[:size], 0.0)


def score_hamming(
    query: QueryVector,
    feature_words: np.ndarray,
    feature_signatures: np.ndarray,
    word_index: np.ndarray,
    image_pks: np.ndarray,
    tfs: np.ndarray,
    signatures: np.ndarray,
    norms: np.ndarray,
    alive: np.ndarray,
    weighting: WeightingOptions,
    options: ScoringOptions = ScoringOptions(),
) -> np.ndarray:
    """Hamming-embedding scores of every image plus `options.tfidf_weight` times their
    tf-idf cosine (see the module docstring), in one pass over the postings.

    `feature_words` `(N,) int` is each query feature's position in `query.words` (−1 for a
    feature whose word is not weighted) and `feature_signatures` `(N,) uint64` its
    signature; `word_index`, `image_pks`, `tfs` `(P,)` and `signatures` `(O,) uint64`
    (`O = Σ tfs`) are the postings (see `read_postings`); `norms` `(num_pks,)` are the
    images' L2 norms and `alive` `(num_pks,) bool`. Pks past `num_pks` are ignored.
    Returns `(num_pks,) float64`, zero for dead images.

    Cost: one XOR and popcount per (query feature, database occurrence) pair of a word,
    and otherwise work in `P`, in the pairs that pass the Hamming test and in the runs of
    equal `word_index` (a word's postings come as one run per stored row). Pairs are
    formed in levels: level `k` pairs every occurrence of a word with the word's `k`-th
    query feature, so level 0 is a broadcast over the runs, not a fan-out, and only words
    with several query features reach level 1. Within a level the passing pairs come in
    occurrence order, so the votes of one query feature in one image (one posting) are
    contiguous, and burstiness is a run-length sum, not a sort. The votes and the tf-idf
    share accumulate per posting; one `bincount` turns them into the images' scores.
    """
    size = alive.size
    num_postings = int(np.size(tfs))
    feature_words = np.asarray(feature_words, np.int64)
    valid = np.flatnonzero(feature_words >= 0)
    if not valid.size or not num_postings:
        return np.zeros(size)
    word_index, tfs = np.asarray(word_index), np.asarray(tfs)
    signatures = np.asarray(signatures, np.uint64)
    feature_signatures = np.asarray(feature_signatures, np.uint64)
    # Query features grouped by word: the k-th feature of word w is by_word[word_start[w] + k].
    by_word = valid[np.argsort(feature_words[valid], kind="stable")]
    per_word = np.bincount(feature_words[valid], minlength=query.words.size)
    word_start = np.cumsum(per_word) - per_word
    # The query's L2 norm (each weighted word has a feature: `per_word` is the query's tf).
    query_norm = float(np.sqrt(((term_weights(per_word, weighting) * query.idf) ** 2).sum()))
    # Runs of postings of one word: their first posting, word, postings and occurrences.
    run_start = np.r_[0, np.flatnonzero(word_index[1:] != word_index[:-1]) + 1]
    run_word = word_index[run_start].astype(np.int64)
    run_postings = np.diff(np.r_[run_start, num_postings])
    # Postings of tf > 1 (few), for f(tf) and to map occurrences to postings.
    single = signatures.size == num_postings  # every tf is 1: occurrence i is posting i
    multiple = None if single else np.flatnonzero(tfs > 1)
    if multiple is None:
        run_occurrences = run_postings
        posting_of = None
    else:
        # The posting of each occurrence: one int32 per occurrence, written once, so that
        # mapping the passing pairs back to their postings is a gather.
        posting_of = np.repeat(np.arange(num_postings, dtype=np.int32), tfs)
        run_occurrences = np.diff(
            np.r_[np.searchsorted(posting_of, run_start), posting_of.size]
        ).astype(np.int64)
    run_first_occurrence = np.cumsum(run_occurrences) - run_occurrences
    # Per posting: the tf-idf share first; the posting's votes are added to it below.
    if options.tfidf_weight:
        tf_weight = term_weights(
            np.arange(max(int(tfs.max()), 1) + 1), weighting
        )  # f(tf) by lookup
        word_share = options.tfidf_weight * query.weights * query.idf
        posting_weight = np.repeat(word_share[run_word] * tf_weight[1], run_postings)
        if multiple is not None:
            posting_weight[multiple] = word_share[word_index[multiple]] * tf_weight[tfs[multiple]]
    else:
        posting_weight = np.zeros(num_postings)
    vote_of_distance = np.exp(
        -((np.arange(options.hamming_threshold + 1) / options.hamming_sigma) ** 2)
    )
    word_vote = query.idf**2 / query_norm
    # With inter-image burstiness the votes of each (query feature, posting) pair are kept
    # until every level is done, to count the images each query feature votes in.
    pending: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (posting, vote, feature)

    def add_votes(occurrence: np.ndarray, distance: np.ndarray, level: int) -> None:
        """Add the votes of the passing pairs of one level (ascending `occurrence`) to
        their postings. Sorted `occurrence` is merged with the (few) run boundaries by
        `searchsorted` of the boundaries, not of the occurrences."""
        if not occurrence.size:
            return
        per_run = np.diff(np.r_[np.searchsorted(occurrence, run_first_occurrence), occurrence.size])
        vote = np.repeat(word_vote[run_word], per_run) * vote_of_distance[distance]
        if posting_of is None:  # occurrence i is posting i: one pair per (feature, posting)
            posting = occurrence
        else:
            posting = posting_of[occurrence]
            first = np.flatnonzero(np.r_[True, posting[1:] != posting[:-1]])
            vote = np.add.reduceat(vote, first)
            if options.burstiness:
                vote /= np.sqrt(np.diff(np.r_[first, posting.size]))
            if options.inter_burstiness:  # the entries of each run, now one per posting
                per_run = np.diff(
                    np.r_[np.searchsorted(first, np.cumsum(per_run) - per_run), first.size]
                )
            posting = posting[first]
        if not options.inter_burstiness:
            posting_weight[posting] += vote  # one entry per posting at a level
            return
        feature = np.repeat(
            by_word[np.minimum(word_start[run_word] + level, by_word.size - 1)], per_run
        )
        pending.append((posting, vote, feature))

    threshold = options.hamming_threshold
    # Level 0: every occurrence against the first query feature of its word (the Hamming
    # distance of `indexer.hamming.hamming_distances`, XOR-ed in place).
    first_feature = by_word[np.minimum(word_start, by_word.size - 1)]
    query_signature = np.repeat(feature_signatures[first_feature[run_word]], run_occurrences)
    distance = np.bitwise_count(np.bitwise_xor(signatures, query_signature, out=query_signature))
    featureless = per_word[run_word] == 0  # (none when the postings are of the query's words)
    if featureless.any():
        distance[np.repeat(featureless, run_occurrences)] = threshold + 1
    occurrence = np.flatnonzero(distance <= threshold)
    add_votes(occurrence, distance[occurrence], 0)
    # Levels 1…: the runs of words with more query features.
    runs = np.flatnonzero(per_word[run_word] > 1)
    for k in range(1, int(per_word.max())):
        runs = runs[per_word[run_word[runs]] > k]
        length = run_occurrences[runs]
        occurrence = np.arange(int(length.sum())) + np.repeat(
            run_first_occurrence[runs] - (np.cumsum(length) - length), length
        )
        query_signature = np.repeat(
            feature_signatures[by_word[word_start[run_word[runs]] + k]], length
        )
        distance = np.bitwise_count(
            np.bitwise_xor(signatures[occurrence], query_signature, out=query_signature)
        )
        close = np.flatnonzero(distance <= threshold)
        add_votes(occurrence[close], distance[close], k)
    if pending:
        # Inter-image burstiness: one of a vote's two idf factors becomes the query
        # feature's own, log(N / n), n the images the feature votes in.
        posting, vote, feature = (np.concatenate(parts) for parts in zip(*pending))
        pks = np.asarray(image_pks)[posting]
        live = pks < size
        live[live] = alive[pks[live]]  # deleted images' postings stay until compaction: not counted
        images = max(int(np.count_nonzero(alive)), 1)
        voted_in = np.bincount(feature[live], minlength=feature_words.size)
        feature_idf = np.log(images / np.maximum(voted_in, 1))
        word_idf = query.idf[feature_words[feature]]
        scale = np.divide(
            np.maximum(feature_idf[feature], 0.0),
            word_idf,
            out=np.zeros(vote.size),
            where=word_idf > 0,
        )
        posting_weight += np.bincount(posting, vote * scale, minlength=num_postings)
    scores = np.bincount(image_pks, posting_weight, minlength=size)[:size]
    return np.divide(scores, norms, out=np.zeros(size), where=(norms > 0) & alive)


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
