"""Synthetic index entries and naive reference computations for the storage tests."""

from __future__ import annotations

import numpy as np

from viewfinder.storage.catalogue import NewImage
from viewfinder.storage.index_store import IndexStore


def make_entry(
    image_id: str,
    words,
    rng: np.random.Generator | None = None,
    width: int = 320,
    height: int = 240,
    **fields,
) -> NewImage:
    """A `NewImage` with the given visual words and random keypoint geometry."""
    rng = rng or np.random.default_rng(0)
    words = np.asarray(words, np.int32)
    n = words.size
    keypoints = np.c_[
        rng.uniform(0, width, n),
        rng.uniform(0, height, n),
        rng.uniform(1.5, 40.0, n),
        rng.uniform(0, 360, n),
    ].astype(np.float32)
    return NewImage(
        image_id=image_id, width=width, height=height, keypoints=keypoints, words=words, **fields
    )


def random_entries(
    num_images: int,
    num_words: int,
    seed: int,
    prefix: str = "img",
    min_features: int = 5,
    max_features: int = 60,
) -> list[NewImage]:
    """`num_images` entries with random words in `0 … num_words-1` (repeats allowed)."""
    rng = np.random.default_rng(seed)
    return [
        make_entry(
            f"{prefix}{i}",
            rng.integers(0, num_words, rng.integers(min_features, max_features)),
            rng,
        )
        for i in range(num_images)
    ]


def naive_df(entries: list[NewImage], num_words: int) -> np.ndarray:
    """Document frequency of every word over `entries`, by a plain loop."""
    df = np.zeros(num_words, np.int64)
    for entry in entries:
        for w in set(int(v) for v in entry.words):
            df[w] += 1
    return df


def naive_postings(entries: list[NewImage], pks: list[int]) -> dict[int, dict[int, int]]:
    """word → {pk: tf} by a plain loop."""
    out: dict[int, dict[int, int]] = {}
    for entry, pk in zip(entries, pks, strict=True):
        for w in entry.words:
            per_word = out.setdefault(int(w), {})
            per_word[pk] = per_word.get(pk, 0) + 1
    return out


def read_back(store: IndexStore, words) -> dict[int, dict[int, int]]:
    """word → {pk: tf} as `IndexStore.read_postings` returns them (tfs summed over segments)."""
    words = np.asarray(sorted(set(int(w) for w in words)), np.int64)
    read = store.read_postings(words)
    word_index, pks, tfs = read.word_index, read.image_pks, read.tfs
    out: dict[int, dict[int, int]] = {}
    for i, pk, tf in zip(word_index, pks, tfs, strict=True):
        per_word = out.setdefault(int(words[i]), {})
        assert int(pk) not in per_word, "an image appears twice in one word's postings"
        per_word[int(pk)] = int(tf)
    return out
