"""tf-idf weighting of bag-of-words vectors (Sivic & Zisserman, ICCV 2003, §4).

A document's weight for word w is `f(tf_w) · idf_w` with `idf_w = ln(N / df_w)` and
`f(tf) = tf ** tf_power`. `tf_power < 1` damps bursts of repeated structure (Jégou, Douze
& Schmid, "On the burstiness of visual elements", CVPR 2009, §4).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class WeightingOptions:
    """Index-wide weighting; stored in the index so queries use what images were built with."""

    tf_power: float = 0.5  # f(tf) = tf ** tf_power; 1 = plain term frequency

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str | None) -> "WeightingOptions":
        return cls(**json.loads(text)) if text else cls()


def idf(df: np.ndarray, num_images: int) -> np.ndarray:
    """`ln(N / df)` for `(W,) int` document frequencies; 0 where df is 0. → `(W,) float64`."""
    df = np.asarray(df, np.float64)
    ratio = np.divide(max(num_images, 1), df, out=np.ones_like(df), where=df > 0)
    return np.maximum(np.log(ratio), 0.0)


def term_weights(tf: np.ndarray, options: WeightingOptions) -> np.ndarray:
    """`f(tf)` for `(n,)` term counts → `(n,) float64`."""
    tf = np.asarray(tf, np.float64)
    return tf if options.tf_power == 1.0 else tf ** options.tf_power


def bag_of_words(words: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct words `(W,) int64` of an image and their term counts `(W,) int64`."""
    return np.unique(np.asarray(words, np.int64), return_counts=True)


def vector_norms(tf: np.ndarray, word_idf: np.ndarray, options: WeightingOptions) -> tuple[float, float]:
    """L1 and L2 norms of the weighted vector `f(tf) · idf` of one image."""
    v = term_weights(tf, options) * word_idf
    return float(np.abs(v).sum()), float(np.sqrt((v * v).sum()))
