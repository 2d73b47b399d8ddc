"""tf-idf weighting of bag-of-words vectors (Sivic & Zisserman, ICCV 2003, §4).

A document's weight for word w is `f(tf_w) · idf_w` with `idf_w = ln(N / df_w)` and
`f(tf) = tf ** tf_power`. `tf_power < 1` damps bursts of repeated structure (Jégou, Douze
& Schmid, "On the burstiness of visual elements", CVPR 2009, §4). Words found in too many
images get weight 0 (a stop list, Sivic & Zisserman 2003, §4.1): they carry almost no
information and their long posting lists dominate the cost of a query.

The idf vector is *frozen* when an index is prepared (`frozen_idf`) and used for the norms
of every image and for every query until the next `prepare`, so a score is an exact cosine
(or L1 similarity) between two vectors weighted alike, whatever was added or deleted since.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class WeightingOptions:
    """Index-wide weighting; stored in the index so queries use what images were built with."""

    tf_power: float = 0.5  # f(tf) = tf ** tf_power; 1 = plain term frequency
    stop_fraction: float = 0.05  # words found in more than this share of the images …
    stop_min_df: int = (
        100  # … and in more than this many images get weight 0 (no stop list on small indexes)
    )

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str | None) -> WeightingOptions:
        return cls(**json.loads(text)) if text else cls()


def idf(df: np.ndarray, num_images: int) -> np.ndarray:
    """`ln(N / df)` for `(W,) int` document frequencies; 0 where df is 0. → `(W,) float64`."""
    df = np.asarray(df, np.float64)
    ratio = np.divide(max(num_images, 1), df, out=np.ones_like(df), where=df > 0)
    return np.maximum(np.log(ratio), 0.0)


def scored_words(df: np.ndarray, num_images: int, options: WeightingOptions) -> np.ndarray:
    """`(W,) bool`: True for words that are weighted (present, and not too frequent)."""
    limit = max(options.stop_fraction * num_images, options.stop_min_df)
    return (np.asarray(df) > 0) & (np.asarray(df) <= limit)


def frozen_idf(df: np.ndarray, num_images: int, options: WeightingOptions) -> np.ndarray:
    """The idf vector an index freezes at `prepare`: `ln(N / df)`, 0 for stop words and for
    words no image holds. `(W,) int` document frequencies → `(W,) float32`."""
    return np.where(scored_words(df, num_images, options), idf(df, num_images), 0.0).astype(
        np.float32
    )


def term_weights(tf: np.ndarray, options: WeightingOptions) -> np.ndarray:
    """`f(tf)` for `(n,)` term counts → `(n,) float64`."""
    tf = np.asarray(tf, np.float64)
    return tf if options.tf_power == 1.0 else tf**options.tf_power


def bag_of_words(words: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct words `(W,) int64` of an image and their term counts `(W,) int64`."""
    return np.unique(np.asarray(words, np.int64), return_counts=True)


def vector_norms(
    tf: np.ndarray, word_idf: np.ndarray, options: WeightingOptions
) -> tuple[float, float]:
    """L1 and L2 norms of the weighted vector `f(tf) · idf` of one image."""
    v = term_weights(tf, options) * word_idf
    return float(np.abs(v).sum()), float(np.sqrt((v * v).sum()))


def image_norms(
    words: np.ndarray, idf_of_word: np.ndarray, options: WeightingOptions
) -> tuple[float, float]:
    """L1 and L2 norms of an image given by its `(N,)` visual words, weighted by the
    `(num_words,)` idf vector."""
    w, tf = bag_of_words(words)
    return vector_norms(tf, np.asarray(idf_of_word, np.float64)[w], options)
