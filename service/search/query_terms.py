"""What the query pipeline needs of a query once it is quantised, from an uploaded photo
or from an image already in the index.

An indexed image keeps its keypoint geometry, its visual words, its descriptor codes
(when the index keeps them) and, in its postings, the Hamming signature of each feature;
its SIFT descriptors are not kept. So a query by an indexed image ranks with its stored
words and the signatures read back from its own postings (Hamming embedding exactly as
for an upload of the same features; tf-idf when the postings carry none), and forms
tentative matches from its decoded codes within each word's own cell (an upload is also
assigned to the next nearest cell, which needs its descriptors) or from shared words.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from viewfinder.indexer.features import Features
from viewfinder.service.search.region import Roi
from viewfinder.storage.catalogue import ImageRecord
from viewfinder.storage.index_store import IndexReader
from viewfinder.storage.inverted_file import Postings


@dataclass(frozen=True)
class QueryTerms:
    """A query as the pipeline reads it. `keypoints` `(N, 4) float32` (original px) and
    `words` `(N,) int32`; `signatures` `(N,) uint64` or None; `scale` is detection pixels
    per original pixel. An upload has `descriptors` `(N, 128) float32`; an indexed image
    has its `codes` `(N, width) int8` (or none) and `own_pk`, its internal pk."""

    keypoints: np.ndarray
    words: np.ndarray
    signatures: np.ndarray | None
    width: int
    height: int
    scale: float
    descriptors: np.ndarray | None = None
    codes: np.ndarray | None = None
    own_pk: int | None = None
    # Multiple assignment: further (word, signature) entries of the query's features for ranking.
    extra_words: np.ndarray | None = None
    extra_signatures: np.ndarray | None = None
    # Angle and scale codes `(N,) uint16` of the features, then of the extra entries
    # (`viewfinder.indexer.keypoint_geometry`), for weak geometric consistency.
    geometry: np.ndarray | None = None
    extra_geometry: np.ndarray | None = None
    region: Roi | None = None  # the part of the photo searched (query px); None: all of it

    @property
    def view(self) -> Roi:
        """The part of the query searched, `(x0, y0, x1, y1)` query pixels."""
        return (
            self.region
            if self.region is not None
            else (0.0, 0.0, float(self.width), float(self.height))
        )

    @property
    def ranking_words(self) -> np.ndarray:
        """The words the query ranks with: its own, then those of multiple assignment."""
        return (
            self.words
            if self.extra_words is None
            else np.concatenate([self.words, self.extra_words])
        )

    @property
    def ranking_signatures(self) -> np.ndarray | None:
        """The signatures of `ranking_words`, None when some are not known."""
        if self.extra_words is None:
            return self.signatures
        if self.signatures is None or self.extra_signatures is None:
            return None
        return np.concatenate([self.signatures, self.extra_signatures])

    @property
    def ranking_geometry(self) -> np.ndarray | None:
        """The geometry codes of `ranking_words`, None when some are not known."""
        if self.extra_words is None:
            return self.geometry
        if self.geometry is None or self.extra_geometry is None:
            return None
        return np.concatenate([self.geometry, self.extra_geometry])

    @property
    def num_features(self) -> int:
        return int(self.keypoints.shape[0])


def detection_scale(width: int, height: int, max_side: int) -> float:
    """Detection pixels per original pixel of an image of `width × height` px shrunk to
    `max_side` before detection (as `viewfinder.indexer.decode.decode_image` does)."""
    longest = max(width, height)
    if not max_side or longest <= max_side:
        return 1.0
    return max(1, round(width * max_side / longest)) / width


def indexed_image_terms(
    reader: IndexReader, pk: int, record: ImageRecord, max_side: int
) -> QueryTerms | None:
    """The terms of the indexed image `pk` (its `record`), read through `reader`; None when
    its keypoints are not stored. Its signatures come later, from its postings
    (`signatures_in_postings`)."""
    stored = reader.keypoints([pk]).get(pk)
    if stored is None:
        return None
    geometry, words = stored
    codes = reader.descriptor_codes([pk]).get(pk)
    return QueryTerms(
        geometry,
        words,
        None,
        record.width,
        record.height,
        detection_scale(record.width, record.height, max_side),
        codes=codes,
        own_pk=pk,
    )


def features_terms(
    features: Features,
    words: np.ndarray,
    signatures: np.ndarray | None,
    extra_words: np.ndarray | None = None,
    extra_signatures: np.ndarray | None = None,
    region: Roi | None = None,
) -> QueryTerms:
    """The terms of an upload's `features` (those inside `region`, when given), quantised
    to `words`."""
    return QueryTerms(
        features.keypoints,
        words,
        signatures,
        features.width,
        features.height,
        features.scale,
        descriptors=features.descriptors,
        extra_words=extra_words,
        extra_signatures=extra_signatures,
        region=region,
    )


@dataclass(frozen=True)
class IndexedFeatures:
    """Features of an indexed image that join a query's ranking: the image `pk`, all its
    words `(M,) int32` in keypoint order and `keep` `(K,) int64`, the features that join.
    Their signatures and geometry codes are read from the image's own postings
    (`signatures_in_postings`), which need every feature of a kept word: hence all the
    words, not only the kept ones. `points` `(M, 2)` (the image's keypoint positions, px)
    and `query_from_db` `(3, 3)`, when given, carry the codes into the query's frame (the
    verified hits of query expansion)."""

    pk: int
    words: np.ndarray
    keep: np.ndarray
    points: np.ndarray | None = None
    query_from_db: np.ndarray | None = None

    @classmethod
    def every(cls, pk: int, words: np.ndarray) -> IndexedFeatures:
        return cls(pk, np.asarray(words), np.arange(np.size(words)))

    @property
    def kept_words(self) -> np.ndarray:
        return self.words[self.keep]


def signatures_in_postings(
    postings: Postings, pk: int, positions: np.ndarray, field: str = "signatures"
) -> np.ndarray | None:
    """The `(N,) uint64` signatures (or, with `field="geometry"`, `(N,) uint16` geometry
    codes) of image `pk`'s own features, read from `postings` (those of its weighted words,
    as `read_postings` returns them); `positions` `(N,)` is each feature's index into the
    query's words, −1 for an unweighted word (0, never read). A posting holds one image's
    occurrences of one word in keypoint order (`group_postings` sorts stably), so the j-th
    feature of a word gets the j-th value. None when the postings carry no such values or
    do not cover the features."""
    values = getattr(postings, field)
    if values is None:
        return None
    tfs = postings.tfs.astype(np.int64)
    offsets = np.concatenate([[0], np.cumsum(tfs)[:-1]]) if tfs.size else np.zeros(0, np.int64)
    own = np.flatnonzero(postings.image_pks == pk)
    num_words = int(positions.max(initial=-1)) + 1
    start = np.full(max(num_words, 1), -1, np.int64)
    count = np.zeros(max(num_words, 1), np.int64)
    inside = postings.word_index[own] < num_words
    start[postings.word_index[own][inside]] = offsets[own][inside]
    count[postings.word_index[own][inside]] = tfs[own][inside]
    weighted = np.flatnonzero(positions >= 0)
    out = np.zeros(positions.size, values.dtype)
    if not weighted.size:
        return out
    order = weighted[np.argsort(positions[weighted], kind="stable")]
    sorted_positions = positions[order]
    first = np.searchsorted(sorted_positions, sorted_positions, side="left")
    rank = np.arange(order.size) - first
    if np.any(start[sorted_positions] < 0) or np.any(rank >= count[sorted_positions]):
        return None
    out[order] = values[start[sorted_positions] + rank]
    return out
