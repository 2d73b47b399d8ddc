"""tf-idf scoring of database images against a query over the inverted file.

Scores follow Nistér & Stewénius (CVPR 2006, §4): query and database vectors are
weighted by `f(tf)·idf` and normalised; with the L2 norm the score is their cosine, with
the L1 norm it is `Σ_w min(q_w, d_w)` (= 1 − ‖q − d‖₁ / 2 for unit-L1 vectors, their
eq. 5 up to an affine map). The cost is the summed length of the query words' postings;
words in too many images are skipped (a stop list, Sivic & Zisserman 2003, §4.1), which
bounds that cost and removes words that carry almost no information.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from indexer.weighting import WeightingOptions, bag_of_words, idf, term_weights
from storage.index_store import IndexStore


@dataclass(frozen=True)
class ScoringOptions:
    """Bag-of-words ranking settings."""

    norm: str = "l2"  # 'l1' or 'l2': vector normalisation and matching score
    stop_fraction: float = 0.05  # skip words found in more than this share of the images …
    stop_min_df: int = 100  # … and in more than this many images (no stop list on small indexes)


@dataclass(frozen=True)
class Ranking:
    """Top candidates: internal image pks `(K,) int64` and scores `(K,) float64`, best first."""

    pks: np.ndarray
    scores: np.ndarray
    num_postings: int  # postings read (the cost of the query)


class ImageTable:
    """Per-image arrays the scorer needs, indexed by pk, refreshed when the index changes.

    Holds `norm_l1`, `norm_l2` `(P,) float64` and `alive` `(P,) bool`. A refresh reads only
    images added since the last one, unless norms were recomputed.
    """

    def __init__(self, store: IndexStore) -> None:
        self.store = store
        self.generation = -1
        self.norms_generation: str | None = None
        self.norm_l1 = np.zeros(1)
        self.norm_l2 = np.zeros(1)
        self.alive = np.zeros(1, bool)
        self.num_alive = 0
        self._lock = threading.Lock()

    def refresh(self) -> None:
        generation = self.store.generation()
        if generation == self.generation:
            return
        with self._lock:
            norms_generation = self.store.get_meta("norms_generation")
            if norms_generation != self.norms_generation:
                self.norm_l1, self.norm_l2, self.alive = np.zeros(1), np.zeros(1), np.zeros(1, bool)
            last = self.alive.size - 1
            pks, l1, l2, deleted = self.store.image_norms(after_pk=last)
            if pks.size:
                size = int(pks.max()) + 1
                norm_l1, norm_l2, alive = np.zeros(size), np.zeros(size), np.zeros(size, bool)
                norm_l1[: self.alive.size], norm_l2[: self.alive.size] = self.norm_l1, self.norm_l2
                alive[: self.alive.size] = self.alive
                norm_l1[pks], norm_l2[pks], alive[pks] = l1, l2, ~deleted
                self.norm_l1, self.norm_l2, self.alive = norm_l1, norm_l2, alive
            deleted = self.store.deleted_pks()
            self.alive[deleted[deleted < self.alive.size]] = False
            self.alive[0] = False
            self.num_alive = int(self.alive.sum())
            self.norms_generation, self.generation = norms_generation, generation


def stop_mask(df: np.ndarray, num_images: int, options: ScoringOptions) -> np.ndarray:
    """`(W,) bool`: True for words that are scored (present, and not too frequent)."""
    limit = max(options.stop_fraction * num_images, options.stop_min_df)
    return (df > 0) & (df <= limit)


def score_postings(query_weights: np.ndarray, word_idf: np.ndarray, word_index: np.ndarray,
                   image_pks: np.ndarray, tfs: np.ndarray, table: ImageTable,
                   weighting: WeightingOptions, norm: str) -> np.ndarray:
    """Scores of every image from the postings of the query's words.

    `query_weights` `(W,)` is the normalised query vector, `word_idf` `(W,)`;
    `word_index`, `image_pks`, `tfs` `(P,)` are the postings (see `read_postings`).
    Returns `(num_pks,) float64`, zero for dead images.
    """
    size = table.alive.size
    db_weight = word_idf[word_index] * term_weights(tfs, weighting)
    if norm == "l2":
        scores = np.bincount(image_pks, query_weights[word_index] * db_weight, minlength=size)
        scores = np.divide(scores, table.norm_l2, out=np.zeros(size), where=table.norm_l2 > 0)
    elif norm == "l1":
        norms = table.norm_l1[image_pks]
        db_weight = np.divide(db_weight, norms, out=np.zeros_like(db_weight), where=norms > 0)
        scores = np.bincount(image_pks, np.minimum(query_weights[word_index], db_weight), minlength=size)
    else:
        raise ValueError(f"unknown norm {norm!r}; expected 'l1' or 'l2'")
    return np.where(table.alive, scores[:size], 0.0)


def rank(store: IndexStore, table: ImageTable, query_words: np.ndarray, shortlist: int,
         weighting: WeightingOptions, options: ScoringOptions = ScoringOptions()) -> Ranking:
    """The `shortlist` best images for a query given by its `(N,) int32` visual words."""
    table.refresh()
    words, tf = bag_of_words(query_words)
    df = store.document_frequencies(words) if words.size else np.zeros(0, np.int64)
    keep = stop_mask(df, table.num_alive, options)
    words, tf, df = words[keep], tf[keep], df[keep]
    word_idf = idf(df, table.num_alive)
    q = term_weights(tf, weighting) * word_idf
    total = np.abs(q).sum() if options.norm == "l1" else np.sqrt((q * q).sum())
    if not words.size or total <= 0:
        return Ranking(np.zeros(0, np.int64), np.zeros(0), 0)
    q = q / total
    word_index, image_pks, tfs = store.read_postings(words)
    if image_pks.size and image_pks.max() >= table.alive.size:
        table.generation = -1  # postings newer than our table: catch up, then score
        table.refresh()
    scores = score_postings(q, word_idf, word_index, image_pks, tfs, table, weighting, options.norm)
    k = min(shortlist, int(np.count_nonzero(scores)))
    if k <= 0:
        return Ranking(np.zeros(0, np.int64), np.zeros(0), int(image_pks.size))
    top = np.argpartition(-scores, k - 1)[:k]
    top = top[np.lexsort((top, -scores[top]))]
    return Ranking(top.astype(np.int64), scores[top], int(image_pks.size))
