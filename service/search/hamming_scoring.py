"""Hamming-embedding scoring over posting arrays (`hamming_scores`; the model is stated in
`viewfinder.service.search.scoring`'s docstring): the votes of every (query feature,
database occurrence) pair of a word within the Hamming threshold, damped for burstiness on
both sides, optionally kept only where they agree on one angle and scale difference (weak
geometric consistency, `viewfinder.service.search.weak_geometry`), plus a share of the
tf-idf cosine.

The votes are cast by `hamming_kernel`'s compiled loops when numba is installed, by the
numpy below otherwise (the same votes). Pure: arrays in, arrays out; reading the postings
is the caller's.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from viewfinder.indexer.weighting import WeightingOptions, term_weights
from viewfinder.service.search import hamming_kernel
from viewfinder.service.search.scoring import (
    DatabaseBurstiness,
    ImageWeights,
    PostingArrays,
    QueryVector,
    ScoringOptions,
)
from viewfinder.service.search.weak_geometry import GeometricVotes


@dataclass(frozen=True)
class QueryFeatures:
    """The query's features for Hamming embedding: each one's position in
    `QueryVector.words` `(N,) int64` (−1 for a feature whose word is not weighted, see
    `feature_word_positions`), its signature `(N,) uint64` and, for weak geometric
    consistency, its angle and scale code `(N,) uint16` (or None)."""

    positions: np.ndarray
    signatures: np.ndarray
    geometry: np.ndarray | None = None


@dataclass(frozen=True)
class HammingScores:
    """The scores of one query. Without weak geometric consistency `base` `(num_pks,)
    float64` is every image's score and `votes` is None. With it, `base` is the tf-idf
    share alone and each image adds the weakly consistent score of its `votes`
    (`weak_geometry.GeometricVotes`), divided by its `norms` `(num_pks,)`; `top` scores
    only the images that can reach the best `k` exactly."""

    base: np.ndarray
    votes: GeometricVotes | None = None
    norms: np.ndarray | None = None

    def all(self) -> np.ndarray:
        """`(num_pks,) float64`: every image's score."""
        if self.votes is None:
            return self.base
        return self._exact(np.flatnonzero(self._bounds() > 0), np.zeros_like(self.base))

    def top(self, k: int) -> np.ndarray:
        """`(num_pks,) float64` scores whose best `k` (with their order and values) are
        those of `all`, the others at most the `k`-th best.

        An image's weakly consistent score is at most the weight of its votes (its peak
        holds some of them), so its bound is `base + Σ votes / norm`. Images are scored
        exactly in decreasing order of their bounds, four times `k` (at least 256) first,
        more while the best bound left out reaches the `k`-th exact score."""
        if self.votes is None:
            return self.base
        bounds = self._bounds()
        positive = int(np.count_nonzero(bounds > 0))
        count = min(max(4 * k, 256), positive)
        while True:
            if count >= positive:
                return self.all()
            chosen = np.argpartition(-bounds, count)[:count]
            out = self._exact(chosen, np.zeros_like(self.base))
            best = np.sort(out[chosen])[::-1]
            kth = best[min(k, best.size) - 1] if best.size else 0.0
            left = -np.partition(-bounds, count)[count]  # the best bound not scored
            if left < kth:  # strictly: an image left out cannot even tie the k-th
                return out
            count *= 4

    def _bounds(self) -> np.ndarray:
        assert self.votes is not None and self.norms is not None
        totals = self.votes.totals(self.base.size)
        return self.base + np.divide(
            totals, self.norms, out=np.zeros_like(totals), where=self.norms > 0
        )

    def _exact(self, pks: np.ndarray, out: np.ndarray) -> np.ndarray:
        assert self.votes is not None and self.norms is not None
        consistent = self.votes.scores_of(pks)
        norms = self.norms[pks]
        out[pks] = self.base[pks] + np.divide(
            consistent, norms, out=np.zeros_like(consistent), where=norms > 0
        )
        return out


@dataclass(frozen=True)
class Population:
    """What inter-image burstiness counts over the images searched: the live `images` and,
    for each of the query's `(F,)` features, the live images it votes in `voted_in` `(F,)
    int64`. Counts of disjoint parts of a collection (shards) add up to the collection's."""

    images: int
    voted_in: np.ndarray

    def __add__(self, other: Population) -> Population:
        return Population(self.images + other.images, self.voted_in + other.voted_in)

    @staticmethod
    def summed(populations: Sequence[Population]) -> Population:
        """The collection's population: the parts' summed (those of another length, from a
        part that read no postings, count their images only)."""
        sizes = {p.voted_in.size for p in populations if p.voted_in.size}
        if len(sizes) > 1:
            raise ValueError("the parts counted different query features")
        size = sizes.pop() if sizes else 0
        images = sum(p.images for p in populations)
        voted_in = sum(
            (p.voted_in for p in populations if p.voted_in.size), np.zeros(size, np.int64)
        )
        return Population(images, voted_in)


class HammingPass:
    """The Hamming votes of one query over its postings, before they become scores: its
    `population` (what inter-image burstiness counts) is known once every vote is, and
    `scores` may take the population of a larger collection that these postings are part
    of, so that a shard scores exactly as one index holding every shard's images would."""

    def __init__(
        self,
        query: QueryVector,
        features: QueryFeatures,
        postings: PostingArrays,
        weighting: WeightingOptions,
        options: ScoringOptions = ScoringOptions(),
    ) -> None:
        self.postings = postings
        self.num_features = int(np.size(features.positions))
        self.voter: _HammingVoter | None = None
        if not np.any(np.asarray(features.positions) >= 0) or not np.size(postings.tfs):
            return
        voter = _HammingVoter(query, features, postings, weighting, options)
        if voter.compiled is None:  # the numpy path (see `hamming_kernel.enabled`)
            pairs = voter.passing_pairs()
            if options.database_burstiness is not DatabaseBurstiness.NONE:
                pairs = voter.damped_on_database_side(list(pairs))
            for occurrence, distance, level, factor in pairs:
                voter.add_votes(occurrence, distance, level, factor)
        self.voter = voter

    def population(self, alive: np.ndarray) -> Population:
        """The live images of `alive` `(num_pks,) bool` and the live images each query
        feature votes in."""
        images = int(np.count_nonzero(alive))
        voter = self.voter
        if voter is None or not voter.pending:
            return Population(images, np.zeros(self.num_features, np.int64))
        return Population(images, voter.voted_in(alive))

    def scores(self, images: ImageWeights, population: Population | None = None) -> HammingScores:
        """`(num_pks,) float64` scores, zero for dead images, with the votes binned by
        geometry (see `HammingScores`); inter-image burstiness counts `population`
        (default: these postings' own, `population(images.alive)`)."""
        size = images.alive.size
        voter = self.voter
        if voter is None:
            return HammingScores(np.zeros(size))
        if population is None:
            population = self.population(images.alive)
        scores = voter.image_sums(size, population)
        normalised = np.divide(
            scores, images.norms, out=np.zeros(size), where=(images.norms > 0) & images.alive
        )
        if not (voter.pending and voter.weak_geometry):
            return HammingScores(normalised)
        norms = np.where(images.alive, images.norms, 0.0)
        return HammingScores(normalised, voter.consistent_votes(images.alive, population), norms)


def hamming_scores(
    query: QueryVector,
    features: QueryFeatures,
    postings: PostingArrays,
    images: ImageWeights,
    weighting: WeightingOptions,
    options: ScoringOptions = ScoringOptions(),
) -> HammingScores:
    """Hamming-embedding scores of every image plus `options.tfidf_weight` times their
    tf-idf cosine (see the module docstring), in one pass over the postings, which must
    carry signatures; `images.norms` are L2 norms. Returns `(num_pks,) float64`, zero for
    dead images, with the votes binned by geometry (see `HammingScores`). The same as
    `HammingPass(…).scores(images)`.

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
    return HammingPass(query, features, postings, weighting, options).scores(images)


class _HammingVoter:
    """The state of one `hamming_scores` pass: the query's features grouped by word, the
    runs of postings of one word, and the weight accumulated per posting."""

    def __init__(
        self,
        query: QueryVector,
        features: QueryFeatures,
        postings: PostingArrays,
        weighting: WeightingOptions,
        options: ScoringOptions,
    ) -> None:
        self.options = options
        self.postings = postings
        self.query_geometry = features.geometry
        self.weak_geometry = (
            options.weak_geometry
            and features.geometry is not None
            and getattr(postings, "geometry", None) is not None
        )
        num_postings = int(np.size(postings.tfs))
        feature_words = np.asarray(features.positions, np.int64)
        self.feature_words = feature_words
        self.feature_signatures = np.asarray(features.signatures, np.uint64)
        self.query = query
        valid = np.flatnonzero(feature_words >= 0)
        word_index, tfs = np.asarray(postings.word_index), np.asarray(postings.tfs)
        self.word_index = word_index
        self.signatures = np.asarray(postings.signatures, np.uint64)
        # Query features grouped by word: the k-th feature of word w is
        # by_word[word_start[w] + k].
        self.by_word = valid[np.argsort(feature_words[valid], kind="stable")]
        self.per_word = np.bincount(feature_words[valid], minlength=query.words.size)
        self.word_start = np.cumsum(self.per_word) - self.per_word
        # The query's L2 norm (each weighted word has a feature: `per_word` is its tf).
        query_norm = float(
            np.sqrt(((term_weights(self.per_word, weighting) * query.idf) ** 2).sum())
        )
        self.vote_of_distance = np.exp(
            -((np.arange(options.hamming_threshold + 1) / options.hamming_sigma) ** 2)
        )
        self.word_vote = query.idf**2 / query_norm
        # With inter-image burstiness the votes of each (query feature, posting) pair are
        # kept until every level is done, to count the images each query feature votes in:
        # (posting, vote, feature) per level. With weak geometric consistency every
        # passing pair is kept: (posting, vote, feature, occurrence, first pair of its
        # (feature, posting)).
        self.pending: list[tuple[np.ndarray, ...]] = []
        word_share = options.tfidf_weight * query.weights * query.idf
        self.compiled: hamming_kernel.CompiledPass | None = None
        if hamming_kernel.enabled():
            self._cast_compiled(word_share, weighting)
            return
        tf_weight = term_weights(np.arange(max(int(tfs.max()), 1) + 1), weighting)
        # Runs of postings of one word: their first posting, word, postings and occurrences.
        run_start = np.r_[0, np.flatnonzero(word_index[1:] != word_index[:-1]) + 1]
        self.run_word = word_index[run_start].astype(np.int64)
        run_postings = np.diff(np.r_[run_start, num_postings])
        # Postings of tf > 1 (few), for f(tf) and to map occurrences to postings.
        single = self.signatures.size == num_postings  # every tf is 1: occurrence i is posting i
        multiple = None if single else np.flatnonzero(tfs > 1)
        self.posting_of: np.ndarray | None = None
        if multiple is None:
            self.run_occurrences = run_postings
        else:
            # The posting of each occurrence: one int32 per occurrence, written once, so
            # that mapping the passing pairs back to their postings is a gather.
            self.posting_of = np.repeat(np.arange(num_postings, dtype=np.int32), tfs)
            self.run_occurrences = np.diff(
                np.r_[np.searchsorted(self.posting_of, run_start), self.posting_of.size]
            ).astype(np.int64)
        self.run_first_occurrence = np.cumsum(self.run_occurrences) - self.run_occurrences
        # Per posting: the tf-idf share first; the posting's votes are added to it.
        if options.tfidf_weight:
            self.posting_weight = np.repeat(word_share[self.run_word] * tf_weight[1], run_postings)
            if multiple is not None:
                self.posting_weight[multiple] = (
                    word_share[word_index[multiple]] * tf_weight[tfs[multiple]]
                )
        else:
            self.posting_weight = np.zeros(num_postings)

    def _cast_compiled(self, share: np.ndarray, weighting: WeightingOptions) -> None:
        """Cast the votes with `hamming_kernel`, as the numpy path does: kept as `pending`
        for inter-image burstiness or weak geometric consistency, else with the scores."""
        by_word = self.by_word
        tables = hamming_kernel.WordTables(
            self.per_word, self.word_start, by_word, self.feature_signatures[by_word],
            self.word_vote, self.vote_of_distance, share,
        )  # fmt: skip
        tfs, image_pks = np.asarray(self.postings.tfs), np.asarray(self.postings.image_pks)
        read = (self.word_index, tfs, self.signatures, image_pks)
        self.compiled = hamming_kernel.CompiledPass(tables, read, weighting)
        if self.weak_geometry or self.options.inter_burstiness:
            votes = self.compiled.votes(self.options, pairs=self.weak_geometry)
            self.pending = [votes] if votes[0].size else []

    def image_sums(self, size: int, population: Population) -> np.ndarray:
        """`(size,) float64`: per image pk, its postings' tf-idf shares plus their votes
        (not those kept for weak geometric consistency), with inter-image burstiness over
        `population`; pks past `size` left out."""
        inter = bool(self.pending) and not self.weak_geometry
        if self.compiled is not None:
            if not (self.weak_geometry or self.options.inter_burstiness):
                return self.compiled.scored(size, self.options)
            scale = self._inter_image_scale(population) if inter else None
            return self.compiled.image_sums(size, self.pending[0] if inter else None, scale)
        posting_weight = self.posting_weight
        if inter:
            posting_weight = posting_weight + self.inter_image_votes(population)
        return np.bincount(self.postings.image_pks, posting_weight, minlength=size)[:size]

    def passing_pairs(self) -> Iterator[tuple[np.ndarray, np.ndarray, int, None]]:
        """Per level `k`, the occurrences `(Q,) int64` (ascending) whose signature is within
        the threshold of their word's `k`-th query feature, their distances `(Q,)`, `k`,
        and no vote factor."""
        threshold = self.options.hamming_threshold
        by_word, word_start, per_word = self.by_word, self.word_start, self.per_word
        run_word, run_occurrences = self.run_word, self.run_occurrences
        # Level 0: every occurrence against the first query feature of its word (the
        # Hamming distance of `indexer.hamming.hamming_distances`, XOR-ed in place).
        first_feature = by_word[np.minimum(word_start, by_word.size - 1)]
        query_signature = np.repeat(
            self.feature_signatures[first_feature[run_word]], run_occurrences
        )
        distance = np.bitwise_count(
            np.bitwise_xor(self.signatures, query_signature, out=query_signature)
        )
        featureless = per_word[run_word] == 0  # none when the postings are the query's words
        if featureless.any():
            distance[np.repeat(featureless, run_occurrences)] = threshold + 1
        occurrence = np.flatnonzero(distance <= threshold)
        yield occurrence, distance[occurrence], 0, None
        # Levels 1…: the runs of words with more query features.
        runs = np.flatnonzero(per_word[run_word] > 1)
        for k in range(1, int(per_word.max())):
            runs = runs[per_word[run_word[runs]] > k]
            length = run_occurrences[runs]
            occurrence = np.arange(int(length.sum())) + np.repeat(
                self.run_first_occurrence[runs] - (np.cumsum(length) - length), length
            )
            query_signature = np.repeat(
                self.feature_signatures[by_word[word_start[run_word[runs]] + k]], length
            )
            distance = np.bitwise_count(
                np.bitwise_xor(self.signatures[occurrence], query_signature, out=query_signature)
            )
            close = np.flatnonzero(distance <= threshold)
            yield occurrence[close], distance[close], k, None

    def damped_on_database_side(
        self, pairs: list[tuple[np.ndarray, np.ndarray, int, None]]
    ) -> Iterator[tuple[np.ndarray, np.ndarray, int, np.ndarray | None]]:
        """`pairs` (of `passing_pairs`) with database-side burstiness (Jégou, Douze & Schmid,
        CVPR 2009, §4.1, applied to the database feature): an occurrence that passes with
        `k` query features keeps only its nearest one (`best`; ties to the lowest level) or
        has each of its votes divided by `√k` (`sqrt`, the factor yielded)."""
        if len(pairs) < 2:  # one level: every occurrence pairs once
            yield from pairs
            return
        every = np.concatenate([occurrence for occurrence, *_ in pairs])
        if self.options.database_burstiness is DatabaseBurstiness.SQRT:
            count = np.bincount(every, minlength=self.signatures.size)
            for occurrence, distance, level, _ in pairs:
                yield occurrence, distance, level, 1.0 / np.sqrt(count[occurrence])
            return
        nearest = np.full(self.signatures.size, self.options.hamming_threshold + 1, np.int64)
        np.minimum.at(nearest, every, np.concatenate([distance for _, distance, *_ in pairs]))
        taken = np.zeros(self.signatures.size, bool)
        for occurrence, distance, level, _ in pairs:
            keep = (distance == nearest[occurrence]) & ~taken[occurrence]
            taken[occurrence[keep]] = True
            yield occurrence[keep], distance[keep], level, None

    def add_votes(
        self,
        occurrence: np.ndarray,
        distance: np.ndarray,
        level: int,
        factor: np.ndarray | None = None,
    ) -> None:
        """Add the votes of the passing pairs of one level (ascending `occurrence`), each
        times its `factor` when given, to their postings. Sorted `occurrence` is merged
        with the (few) run boundaries by `searchsorted` of the boundaries, not of the
        occurrences."""
        if not occurrence.size:
            return
        options, run_word = self.options, self.run_word
        per_run = np.diff(
            np.r_[np.searchsorted(occurrence, self.run_first_occurrence), occurrence.size]
        )
        vote = np.repeat(self.word_vote[run_word], per_run) * self.vote_of_distance[distance]
        if factor is not None:
            vote *= factor
        if self.weak_geometry:
            self._keep_pairs(occurrence, vote, level, per_run)
            return
        if self.posting_of is None:  # occurrence i is posting i: one pair per posting
            posting = occurrence
        else:
            posting = self.posting_of[occurrence]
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
            self.posting_weight[posting] += vote  # one entry per posting at a level
            return
        self.pending.append((posting, vote, self._level_features(level, per_run)))

    def _level_features(self, level: int, per_run: np.ndarray) -> np.ndarray:
        """The query feature of each of `per_run[r]` entries of every run `r` at `level`:
        the `level`-th feature of the run's word."""
        by_word = self.by_word
        return np.repeat(
            by_word[np.minimum(self.word_start[self.run_word] + level, by_word.size - 1)], per_run
        )

    def _live(self, posting: np.ndarray, alive: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The image pk `(V,) int64` of each entry's posting, and which are of live images
        (deleted images' postings stay until compaction; pks past `alive` are not live)."""
        pks = np.asarray(self.postings.image_pks)[posting].astype(np.int64)
        live = pks < alive.size
        live[live] = alive[pks[live]]
        return pks, live

    def _inter_image_scale(self, population: Population) -> np.ndarray:
        """Inter-image burstiness: the factor `(F,)` that turns one of a vote's two idf
        factors into its query feature's own, `log(N / n)`, `N` the live images of
        `population` and `n` those the feature votes in."""
        images = max(population.images, 1)
        feature_idf = np.log(images / np.maximum(population.voted_in, 1))
        word_idf = np.where(self.feature_words >= 0, self.query.idf[self.feature_words], 0.0)
        return np.divide(
            np.maximum(feature_idf, 0.0), word_idf, out=np.zeros(word_idf.size), where=word_idf > 0
        )

    def voted_in(self, alive: np.ndarray) -> np.ndarray:
        """`(F,) int64`: the live images each query feature votes in, from the pending
        votes (one entry per (feature, posting) counted, and a posting is one image)."""
        if self.compiled is not None:
            return self.compiled.voted_in(self.pending[0], alive, self.feature_words.size)
        pending = list(zip(*self.pending, strict=True))
        posting, feature = np.concatenate(pending[0]), np.concatenate(pending[2])
        _, counted = self._live(posting, alive)
        if self.weak_geometry:
            counted &= np.concatenate(pending[4])
        return np.bincount(feature[counted], minlength=self.feature_words.size).astype(np.int64)

    def _keep_pairs(
        self, occurrence: np.ndarray, vote: np.ndarray, level: int, per_run: np.ndarray
    ) -> None:
        """Keep one level's passing pairs for weak geometric consistency, each vote
        divided by √n with burstiness, `n` the pairs of its (query feature, posting)."""
        feature = self._level_features(level, per_run)
        posting = occurrence if self.posting_of is None else self.posting_of[occurrence]
        first = np.r_[True, posting[1:] != posting[:-1]]
        if self.options.burstiness and self.posting_of is not None:
            starts = np.flatnonzero(first)
            counts = np.diff(np.r_[starts, posting.size])
            vote = vote / np.repeat(np.sqrt(counts), counts)
        self.pending.append((posting, vote, feature, occurrence, first))

    def consistent_votes(self, alive: np.ndarray, population: Population) -> GeometricVotes:
        """The kept pairs as votes with their geometry codes, votes of dead images and of
        pks past `alive` left out, inter-image burstiness over `population` applied as in
        `inter_image_votes`."""
        scale = self._inter_image_scale(population) if self.options.inter_burstiness else None
        query_codes = np.asarray(self.query_geometry)
        db_codes = np.asarray(self.postings.geometry)
        if self.compiled is not None:  # one pending part: the compiled pass's
            found = self.compiled.live_votes(self.pending[0], alive, scale, query_codes, db_codes)
            return GeometricVotes(*found, self.options.geometry)
        posting, vote, feature, occurrence, first = (
            np.concatenate(parts) for parts in zip(*self.pending, strict=True)
        )
        pks, live = self._live(posting, alive)
        if scale is not None:
            vote = vote * scale[feature]
        return GeometricVotes(
            pks[live],
            vote[live],
            query_codes[feature[live]],
            db_codes[occurrence[live]],
            self.options.geometry,
        )

    def inter_image_votes(self, population: Population) -> np.ndarray:
        """The pending votes per posting `(P,) float64` with inter-image burstiness: one of
        a vote's two idf factors becomes the query feature's own, `log(N / n)`, counted
        over `population`."""
        posting, vote, feature = (
            np.concatenate(parts) for parts in zip(*self.pending, strict=True)
        )
        scale = self._inter_image_scale(population)[feature]
        return np.bincount(posting, vote * scale, minlength=self.posting_weight.size)
