"""The first stage of a query: the shortlist of images by their bag-of-words score, read
from the inverted file of one consistent state of the index.

`rank` chooses the scoring (`viewfinder.service.search.scoring`): Hamming embedding when
the options ask for it, the norm is L2 and every posting read carries signatures; tf-idf
otherwise. The postings read are capped by `ScoringOptions.max_postings` (`within_budget`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from viewfinder.indexer.weighting import WeightingOptions
from viewfinder.service.search.hamming_scoring import HammingPass, Population, QueryFeatures
from viewfinder.service.search.query_terms import IndexedFeatures, signatures_in_postings
from viewfinder.service.search.scoring import (
    ImageWeights,
    Norm,
    QueryVector,
    Ranking,
    ScoringOptions,
    feature_word_positions,
    query_vector,
    score_postings,
    top_candidates,
    within_budget,
)
from viewfinder.service.search.snapshot import IndexSnapshot
from viewfinder.service.search.weak_geometry import codes_in_query
from viewfinder.storage.inverted_file import Postings


@dataclass(frozen=True)
class RankingQuery:
    """What a ranking searches with: the query's own `words` `(N,) int32` with their
    Hamming `signatures` `(N,) uint64` (None when not known; not needed when `N = 0`), and
    the `indexed` features of images already in the index (an indexed image searched for,
    or the verified hits of query expansion), whose words join the query's and whose
    signatures come from their images' postings. `geometry` `(N,) uint16` are the query
    features' angle and scale codes, for weak geometric consistency (None: not known)."""

    words: np.ndarray
    signatures: np.ndarray | None = None
    indexed: Sequence[IndexedFeatures] = ()
    geometry: np.ndarray | None = None

    def all_words(self) -> np.ndarray:
        """`(N + Σ kept,) int`: the query's words, then the kept words of each `indexed`."""
        words = np.asarray(self.words)
        if not self.indexed:
            return words
        return np.concatenate([words, *(f.kept_words for f in self.indexed)])


class PendingRanking:
    """A ranking whose postings are read and whose votes are cast: `population` is what
    inter-image burstiness counts over its images, and `finish` gives the ranking, under
    that population or a larger collection's that these images are part of (a shard's,
    summed over every shard, scores as one index holding them all)."""

    def __init__(
        self,
        images: ImageWeights,
        num_postings: int,
        votes: HammingPass | None = None,
        scores: np.ndarray | None = None,
    ) -> None:
        self.images = images
        self.num_postings = num_postings
        self.votes = votes
        self.scores = scores  # tf-idf scores, when the ranking has no Hamming votes

    def population(self) -> Population:
        if self.votes is None:
            return Population(int(np.count_nonzero(self.images.alive)), np.zeros(0, np.int64))
        return self.votes.population(self.images.alive)

    def all_scores(self, population: Population | None = None) -> np.ndarray:
        """`(num_pks,) float64`: every image's score, inter-image burstiness counted over
        `population` (default: this ranking's own)."""
        if self.votes is not None:
            return self.votes.scores(self.images, population).all()
        return self.scores if self.scores is not None else np.zeros(self.images.alive.size)

    def finish(self, shortlist: int, population: Population | None = None) -> Ranking:
        """The `shortlist` best images, inter-image burstiness counted over `population`
        (default: this ranking's own)."""
        if self.votes is None:
            if self.scores is None:
                return Ranking.empty(self.num_postings)
            return top_candidates(self.scores, shortlist, self.num_postings)
        scored = self.votes.scores(self.images, population)
        top = top_candidates(scored.top(shortlist), shortlist, self.num_postings)
        return replace(top, votes=scored.votes)


class PostingReader(Protocol):
    """Anything that reads a query's postings (`IndexReader`, `ResidentPostings`)."""

    def read_postings(self, words: np.ndarray) -> Postings: ...


def start_ranking(
    reader: PostingReader,
    snapshot: IndexSnapshot,
    query: RankingQuery,
    weighting: WeightingOptions,
    options: ScoringOptions = ScoringOptions(),
) -> PendingRanking:
    """Read the postings of `query` through `reader`, whose scoring state is `snapshot`,
    and cast its votes; see the module docstring for the scoring chosen."""
    norm = Norm(options.norm)
    words = query.all_words()
    vector = within_budget(
        query_vector(words, snapshot.idf, weighting, norm),
        snapshot.num_images,
        options.max_postings,
    )
    images = ImageWeights(snapshot.norms(norm is Norm.L1, options.hubness), snapshot.alive)
    if not vector.words.size:
        return PendingRanking(images, 0)
    postings = reader.read_postings(vector.words)
    num_postings = int(postings.image_pks.size)
    signatures = None
    if options.hamming and norm is Norm.L2 and postings.signatures is not None:
        signatures = _ranking_values(postings, vector, query, "signatures")
    if signatures is not None:
        # One pass: the Hamming votes plus `options.tfidf_weight` times the tf-idf cosine.
        geometry = None
        if options.weak_geometry and postings.geometry is not None:
            geometry = _ranking_values(postings, vector, query, "geometry")
        positions = feature_word_positions(vector, words)
        features = QueryFeatures(positions, signatures, geometry)
        votes = HammingPass(vector, features, postings, weighting, options)
        return PendingRanking(images, num_postings, votes)
    scores = score_postings(vector, postings, images, weighting, norm)
    return PendingRanking(images, num_postings, scores=scores)


def rank(
    reader: PostingReader,
    snapshot: IndexSnapshot,
    query: RankingQuery,
    shortlist: int,
    weighting: WeightingOptions,
    options: ScoringOptions = ScoringOptions(),
) -> Ranking:
    """The `shortlist` best images for `query`, through `reader`, whose scoring state is
    `snapshot`; see the module docstring for the scoring chosen."""
    return start_ranking(reader, snapshot, query, weighting, options).finish(shortlist)


def explicit_query(
    reader: PostingReader, snapshot: IndexSnapshot, features: IndexedFeatures
) -> RankingQuery:
    """The kept features of an indexed image as a query of their own: their words, and
    the signatures and geometry codes read from the image's postings (the geometry carried
    into the query's frame as `rank` carries it), so that ranking with it elsewhere (on
    another shard, which lacks those postings) counts the same votes. Words the frozen
    weighting leaves out (idf 0) get zeros: no ranking weighs them."""
    words = np.asarray(features.words, np.int64)
    keep = np.asarray(features.keep, np.int64)
    weighted = np.unique(words[snapshot.idf[words] > 0]) if words.size else words
    if not weighted.size:  # nothing of it is weighed: its values are never read
        return RankingQuery(
            words[keep].astype(np.int32),
            np.zeros(keep.size, np.uint64),
            (),
            np.zeros(keep.size, np.uint16),
        )
    postings = reader.read_postings(weighted)
    position = np.minimum(np.searchsorted(weighted, words), weighted.size - 1)
    positions = np.where(weighted[position] == words, position, -1)
    signatures = signatures_in_postings(postings, features.pk, positions)
    geometry = signatures_in_postings(postings, features.pk, positions, "geometry")
    if geometry is not None:
        geometry = geometry[keep]
        if features.query_from_db is not None and features.points is not None:
            points = np.asarray(features.points)[keep]
            geometry = codes_in_query(geometry, points, features.query_from_db)
    return RankingQuery(
        words[keep].astype(np.int32),
        None if signatures is None else signatures[keep],
        (),
        geometry,
    )


def _ranking_values(
    postings: Postings, vector: QueryVector, query: RankingQuery, field: str
) -> np.ndarray | None:
    """The `field` values (`signatures` `uint64` or `geometry` `uint16`) of the query's
    features then of every indexed feature, in the order of `RankingQuery.all_words`; an
    indexed feature's geometry is carried into the query's frame when it has a transform.
    None when one of them is not known."""
    dtype = np.uint64 if field == "signatures" else np.uint16
    own_words, own_values = np.asarray(query.words), getattr(query, field)
    if own_words.size and own_values is None:
        return None
    parts = [np.asarray(own_values, dtype)] if own_words.size else []
    for features in query.indexed:
        positions = feature_word_positions(vector, features.words)
        own = signatures_in_postings(postings, features.pk, positions, field)
        if own is None:
            return None
        kept = own[features.keep]
        if field == "geometry" and features.query_from_db is not None:
            if features.points is not None:
                points = np.asarray(features.points)[features.keep]
                kept = codes_in_query(kept, points, features.query_from_db)
        parts.append(kept)
    return np.concatenate(parts) if parts else np.zeros(0, dtype)
