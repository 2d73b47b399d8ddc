"""Hubness: images that score high against every query are damped in the ranking.

Photos of printed text, checkered cloth or brick walls share visual words with almost any
photo, and some of their many-to-many votes survive the Hamming test and weak geometric
consistency: they lead the bag-of-words rankings of queries they have nothing to do with
(hubs of the nearest-neighbour graph; Radovanović, Nanopoulos & Ivanović, JMLR 2010). The
contextual dissimilarity measure of Jégou, Harzallah & Schmid ("A contextual dissimilarity
measure for accurate and efficient image search", CVPR 2007) corrects a similarity by the
density of each image's neighbourhood; this module does it with what `prepare` can afford,
a sample of the collection's own images used as queries:

- `hubness` `r_j` of an image `j` is its `neighbours`-th best score against the sampled
  queries (its own score, as a query of the sample, left out): high only when that many
  queries score it high, as a hub is near many queries (its k-occurrence, in Radovanović
  et al.'s terms), not when a few sampled images truly show the same thing as it;
- its `factor` is `f_j = max(1, (1 + strength · r_j / r̃) / (1 + strength))`, `r̃` the
  median hubness of the images with any score. Its ranking score is divided by `f_j`: an
  image as popular as the median one keeps its score, one many times more popular loses
  that many times, and none gains (so a score stays a cosine, at most 1). An image added
  after the factors were computed has factor 1 until the next `prepare`.

The sample is chosen by image id alone (`sample_ids`), not by the order of storage, so that
the shards of a sharded index and one index holding the same images agree. Pure: arrays
in, arrays out.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class HubnessOptions:
    """How `prepare` measures hubness: up to `sample` images used as queries (0: no
    damping), each image's `neighbours`-th best score over them, and the `strength` of the
    damping.

    The sample is at most `max_fraction` of the collection, and a collection whose sample
    would hold fewer than `min_sample` images (or `sample`, when that is fewer) is not
    surveyed: in a small one the sample holds most of an image's true neighbours (the
    other views of its object), and its `neighbours`-th best score counts them instead of
    its hubness. At the defaults, a collection is surveyed from 6 000 images, with a tenth
    of it up to 1 500 images from 15 000. A larger sample measures the 5th best score of
    an image that is a hub for some queries only (text, a pattern) more surely."""

    sample: int = 1500
    neighbours: int = 5
    strength: float = 2.0
    max_fraction: float = 0.1
    min_sample: int = 600

    def __post_init__(self) -> None:
        if min(self.sample, self.min_sample) < 0 or self.neighbours < 1 or self.strength < 0:
            raise ValueError("sample and min_sample must be ≥ 0, neighbours ≥ 1, strength ≥ 0")
        if not 0 < self.max_fraction <= 1:
            raise ValueError("max_fraction must be in (0, 1]")

    def sample_size(self, num_images: int) -> int:
        """Images ranked as queries in a collection of `num_images` live images (0: it is
        not surveyed)."""
        size = min(self.sample, int(self.max_fraction * num_images + 1e-9))
        return size if size > 0 and size >= min(self.min_sample, self.sample) else 0

    def surveys(self, num_images: int) -> bool:
        """Whether a collection of `num_images` live images is surveyed."""
        return self.sample_size(num_images) > 0


#: The defaults `prepare` measures with.
HUBNESS = HubnessOptions()


def sample_ids(image_ids: Iterable[str], size: int) -> list[str]:
    """The `size` ids whose SHA-256 digests are smallest (all of them when fewer), in that
    order: a sample that depends on the ids alone."""

    def digest(image_id: str) -> bytes:
        return hashlib.sha256(image_id.encode("utf-8")).digest()

    return sorted(image_ids, key=digest)[: max(size, 0)]


class NeighbourScores:
    """The `neighbours` best scores each image pk `0 ≤ pk < size` has received, over the
    score vectors `add`ed (a sampled query's scores of every pk, `(size,) float64`)."""

    def __init__(self, size: int, neighbours: int) -> None:
        self.best = np.zeros((neighbours, size), np.float64)  # ascending down the rows

    def add(self, scores: np.ndarray, own_pk: int | None = None) -> None:
        """Take `scores` `(≤ size,)` in, the query's own pk `own_pk` (if indexed here) left out."""
        row = np.zeros(self.best.shape[1], np.float64)
        count = min(np.asarray(scores).size, row.size)
        row[:count] = np.asarray(scores, np.float64)[:count]
        if own_pk is not None and 0 <= own_pk < row.size:
            row[own_pk] = 0.0
        # The new score replaces the smallest kept one where it is larger; one pass of
        # insertion keeps the rows sorted.
        best = self.best
        best[0] = np.maximum(best[0], row)
        for k in range(1, best.shape[0]):
            swap = best[k - 1] > best[k]
            best[k - 1, swap], best[k, swap] = best[k, swap], best[k - 1, swap]

    def hubness(self) -> np.ndarray:
        """`(size,) float64`: each image's `neighbours`-th best score (0 when fewer queries
        scored it)."""
        return self.best[0].copy()


def median_hubness(hubness: Iterable[np.ndarray]) -> float:
    """The median of the positive values over every array of `hubness` (a sharded index's
    shards give one each), 0 when there is none."""
    positive = np.concatenate([np.asarray(h)[np.asarray(h) > 0] for h in hubness] or [[]])
    return float(np.median(positive)) if positive.size else 0.0


def hub_factors(hubness: np.ndarray, median: float, strength: float) -> np.ndarray:
    """`(size,) float32` divisors of the images' scores (see the module docstring): 1 for
    every image when `median` is 0 (nothing scored) or `strength` is 0."""
    hubness = np.asarray(hubness, np.float64)
    if median <= 0 or strength <= 0:
        return np.ones(hubness.size, np.float32)
    factors = (1.0 + strength * hubness / median) / (1.0 + strength)
    return np.maximum(factors, 1.0).astype(np.float32)
