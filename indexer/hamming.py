"""Hamming embedding: a 64-bit binary signature per feature (Jégou, Douze & Schmid, ECCV 2008).

A visual word says only which cell of the vocabulary a descriptor fell into; in a cell,
matching and non-matching descriptors look the same to bag-of-words scoring. Hamming
embedding adds a short binary signature that locates the descriptor *inside* its cell:

- a fixed random orthogonal projection `P` `(64, D)` (the rows of a seeded QR factor);
- per visual word, the median of each projected coordinate over the training descriptors
  that fell into the word;
- bit `i` of the signature is `(P x)_i > median[word, i]`.

Two descriptors of the same word then vote only when their signatures are within a small
Hamming distance (§3 of the paper), which removes most of the false matches of a word.

A word's median is learnt from the training sample, which gives few descriptors to a fine
word (a 10⁶-descriptor sample spreads ~6 over each of 1.5·10⁵ words). A word with fewer
than `min_samples` training descriptors takes the medians of its deepest ancestor in the
tree that has at least that many (the root's medians at worst), so that no threshold rests
on a handful of points.

Pure: arrays in, arrays out.
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np

#: Version of `HammingEmbedding.to_bytes`'s format.
HAMMING_FORMAT_VERSION = 1
#: Bits per signature: one `uint64` per feature.
SIGNATURE_BITS = 64


@dataclass(frozen=True)
class HammingOptions:
    """Options of `train_hamming_embedding`."""

    min_samples: int = 16  # training descriptors a word needs for medians of its own
    seed: int = 0  # seeds the random projection

    def __post_init__(self) -> None:
        if self.min_samples < 1:
            raise ValueError(f"min_samples must be at least 1, got {self.min_samples}")


@dataclass(frozen=True)
class HammingEmbedding:
    """`projection` `(64, D) float32` with orthonormal rows; `medians` `(num_words, 64)
    float32`, the threshold of each bit in each word (values of float16: stored as such)."""

    projection: np.ndarray
    medians: np.ndarray

    @property
    def num_words(self) -> int:
        return int(self.medians.shape[0])

    def signatures(
        self, descriptors: np.ndarray, words: np.ndarray, chunk: int = 65536
    ) -> np.ndarray:
        """`(N, D)` descriptors quantised to `(N,)` words → `(N,) uint64` signatures
        (bit `i` is bit `i` of the integer)."""
        descriptors = np.asarray(descriptors, np.float32)
        words = np.asarray(words, np.int64)
        if descriptors.ndim != 2 or descriptors.shape[1] != self.projection.shape[1]:
            raise ValueError(
                f"expected (N, {self.projection.shape[1]}) descriptors, got {descriptors.shape}"
            )
        if words.shape != (descriptors.shape[0],):
            raise ValueError(f"expected {descriptors.shape[0]} words, got shape {words.shape}")
        out = np.empty(descriptors.shape[0], np.uint64)
        for start in range(0, descriptors.shape[0], chunk):
            stop = start + chunk
            bits = descriptors[start:stop] @ self.projection.T > self.medians[words[start:stop]]
            out[start:stop] = pack_bits(bits)
        return out

    def to_bytes(self) -> bytes:
        buffer = io.BytesIO()
        np.savez(
            buffer,
            version=np.int64(HAMMING_FORMAT_VERSION),
            projection=self.projection,
            medians=self.medians.astype(np.float16),
        )
        return buffer.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> HammingEmbedding:
        with np.load(io.BytesIO(data)) as z:
            version = int(z["version"])
            if version != HAMMING_FORMAT_VERSION:
                raise ValueError(f"unsupported Hamming embedding format {version}")
            return cls(z["projection"].astype(np.float32), z["medians"].astype(np.float32))


def pack_bits(bits: np.ndarray) -> np.ndarray:
    """`(N, 64) bool` → `(N,) uint64`, column `i` as bit `i`."""
    packed = np.packbits(np.ascontiguousarray(bits, np.uint8), axis=1, bitorder="little")
    return packed.view("<u8").reshape(-1).astype(np.uint64)


def hamming_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Element-wise Hamming distance of two broadcastable `uint64` arrays (`uint8`)."""
    return np.bitwise_count(np.bitwise_xor(a, b))


def random_projection(dims: int, seed: int) -> np.ndarray:
    """`(64, dims) float32`: 64 orthonormal rows of a seeded random rotation."""
    if dims < SIGNATURE_BITS:
        raise ValueError(f"descriptors need at least {SIGNATURE_BITS} dimensions, got {dims}")
    gaussian = np.random.default_rng(seed).standard_normal((dims, dims))
    q, r = np.linalg.qr(gaussian)
    q *= np.sign(np.diag(r))  # a uniformly distributed rotation (Mezzadri 2007)
    return np.ascontiguousarray(q[:, :SIGNATURE_BITS].T, np.float32)


def group_medians(
    values: np.ndarray, groups: np.ndarray, num_groups: int
) -> tuple[np.ndarray, np.ndarray]:
    """Median of each column of `values` `(N, B)` within each group `(N,)` in `0…num_groups-1`.

    Returns `(medians (num_groups, B) float32, counts (num_groups,) int64)`; the medians of
    an empty group are 0. Vectorised: one column-wise sort of `group·span + value` keys,
    `span` exceeding the range of the values, so that the keys sort by group, then value.
    """
    values = np.asarray(values, np.float64)
    groups = np.asarray(groups, np.int64)
    counts = np.bincount(groups, minlength=num_groups)
    medians = np.zeros((num_groups, values.shape[1]), np.float32)
    if not values.size:
        return medians, counts
    low = values.min()
    span = 2.0 * (values.max() - low) + 1.0
    # Column by column in contiguous rows: numpy sorts those much faster than strided columns.
    keys = np.ascontiguousarray((values - low).T)
    keys += groups[None, :] * span
    keys.sort(axis=1)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    present = np.flatnonzero(counts)
    rows = starts[present] + (counts[present] - 1) // 2  # the lower median
    medians[present] = (keys[:, rows].T - present[:, None] * span + low).astype(np.float32)
    return medians, counts


def train_hamming_embedding(
    descriptors: np.ndarray,
    words: np.ndarray,
    ancestors: list[np.ndarray],
    options: HammingOptions = HammingOptions(),
) -> HammingEmbedding:
    """Learn the per-word medians of the projected training descriptors.

    `descriptors` `(N, D)` are (unit-norm) training descriptors, `words` `(N,)` their
    visual words; `ancestors[l]` `(num_words,) int` maps each word to its cell at level
    `l + 1` of the tree, deepest last (the word itself is the deepest level). A word with
    fewer than `options.min_samples` descriptors takes the medians of its deepest ancestor
    cell that has enough, or the medians of the whole sample.
    """
    descriptors = np.asarray(descriptors, np.float32)
    words = np.asarray(words, np.int64)
    if descriptors.ndim != 2 or words.shape != (descriptors.shape[0],):
        raise ValueError(f"descriptors {descriptors.shape} and words {words.shape} do not match")
    if not ancestors:
        raise ValueError("ancestors must hold at least the words' own level")
    num_words = int(ancestors[0].shape[0])
    projection = random_projection(descriptors.shape[1], options.seed)
    projected = descriptors @ projection.T
    overall = (
        np.median(projected, axis=0).astype(np.float32)
        if projected.size
        else np.zeros(SIGNATURE_BITS, np.float32)
    )
    medians = np.tile(overall, (num_words, 1))
    settled = np.zeros(num_words, bool)
    for cells in reversed(ancestors):  # deepest first
        cells = np.asarray(cells, np.int64)
        _, dense = np.unique(cells, return_inverse=True)
        cell_medians, cell_counts = group_medians(projected, dense[words], int(dense.max()) + 1)
        take = ~settled & (cell_counts[dense] >= options.min_samples)
        medians[take] = cell_medians[dense[take]]
        settled |= take
    # Rounded as stored, so that signatures computed before and after a save agree.
    return HammingEmbedding(projection, medians.astype(np.float16).astype(np.float32))
