"""A synthetic collection's postings, drawn per query in memory and cut into shards
exactly: the model of `ranking_benchmark`'s in-memory run (`bench ranking --in-memory`).

The model. `num_images` images of `words_per_image` words drawn from a word law
(`word_laws`); an image holds word `w` with probability `1 − exp(−n p_w)` (Poisson
occurrences), with tf 2 at the Poisson rate of more than one occurrence (tf 1 otherwise);
each occurrence's signature is its word's centre with every bit flipped with
`flip_probability` (`flip_noise`); every image has the expected L2 norm;
the idf is the one `prepare` would freeze from the expected df (stop list included).

Exact cuts. The pks are cut into blocks of `block_images`, a number that does not depend on
how many shards there are. A block's postings of a query's words (presence by geometric
gaps, then tfs, then signature noise) come from its own random stream, seeded by the
query's seed and the block, so the postings of any range of pks are those of the blocks
that overlap it, cut to it: shards holding disjoint ranges draw, between them, exactly what
one shard holding every pk draws, each at about its share of the cost.

Compact form. `CompactPostings` codes a shard's postings as the resident inverted file
(`storage.resident_postings`) does: a row per word, its pks Elias–Fano coded (`pack_pks`),
tfs as `uint8`, one `uint64` signature per occurrence; `decode` is a resident read's work.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from viewfinder.indexer.weighting import WeightingOptions, frozen_idf
from viewfinder.storage.elias_fano import gather_ranges, pack_pks, unpack_pks
from viewfinder.storage.inverted_file import Postings


def flip_noise(size: int, probability: float, rng: np.random.Generator) -> np.ndarray:
    """`(size,) uint64` whose bits are independently 1 with `probability` rounded to a
    multiple of 1/256: from its binary digits, least significant first, `x ← x | r`
    for a 1 and `x ← x & r` for a 0, `r` uniform random words."""
    k = int(round(probability * 256))
    x = np.zeros(size, np.uint64)
    for bit in range(8):
        r = rng.integers(0, 2**64, size, dtype=np.uint64)
        x = (x | r) if (k >> bit) & 1 else (x & r)
    return x if k < 256 else ~np.zeros(size, np.uint64)


@dataclass(frozen=True)
class CollectionLaw:
    """The collection's law per word id, `(num_words,) float64` each: the `idf` `prepare`
    freezes, the `presence` (share of images holding the word) and `more` (share of those
    that hold it more than once); and every image's L2 `norm`."""

    idf: np.ndarray
    presence: np.ndarray
    more: np.ndarray
    norm: float


def collection_law(
    probability: np.ndarray, num_images: int, words_per_image: int, weighting: WeightingOptions
) -> CollectionLaw:
    """The law of `num_images` images of `words_per_image` words drawn with the `(num_words,)`
    word `probability` (Poisson occurrences: `ranking_benchmark`'s in-memory model)."""
    rate = words_per_image * probability  # expected occurrences of each word in an image
    presence = -np.expm1(-rate)
    df = np.rint(presence * num_images).astype(np.int64)
    idf = frozen_idf(df, num_images, weighting).astype(np.float64)
    norm = float(np.sqrt((rate * idf**2).sum()))  # f(tf)² = tf for the default tf^0.5
    more = np.divide(
        presence - rate * np.exp(-rate), presence, out=np.zeros(rate.size), where=presence > 0
    )
    return CollectionLaw(idf, presence, more, norm)


@dataclass(frozen=True)
class PostingDraw:
    """What a shard draws one query's postings from: the query's `seed` and, for each of
    the query's `(W,)` weighted words (`QueryVector.words`), the `rate` `float64` at which an
    image holds it, the share `more` `float64` of those holding it twice, and its signature
    centre `centres` `uint64`; over `num_images` pks in blocks of `block_images`."""

    seed: int
    rate: np.ndarray
    more: np.ndarray
    centres: np.ndarray
    num_images: int
    block_images: int
    flip_probability: float


def shard_range(num_images: int, num_shards: int, shard: int) -> tuple[int, int]:
    """`(lo, hi)`: shard `shard` of `num_shards` holds the pks `lo ≤ pk < hi`."""
    return shard * num_images // num_shards, (shard + 1) * num_images // num_shards


def _block_postings(draw: PostingDraw, block: int, lo: int, hi: int) -> tuple[np.ndarray, ...]:
    """The postings of block `block` among pks `lo ≤ pk < hi`: `(word (P,) int64, pk (P,)
    int64, tf (P,) uint16, signature (Σ tf,) uint64)`, block by word then pk. The whole
    block is drawn from its stream (gaps, then tfs, then noise), then cut to `[lo, hi)`."""
    start = block * draw.block_images
    size = min(draw.block_images, draw.num_images - start)
    rng = np.random.default_rng([draw.seed, block])
    mean = draw.rate * size
    # Gaps for six standard deviations past a word's mean count: too few (its last
    # postings in the block lost) is a far tail.
    gaps_of = (np.ceil(mean + 6 * np.sqrt(mean)) + 8).astype(np.int64)
    position = np.cumsum(rng.geometric(np.repeat(draw.rate, gaps_of)))
    ends = np.cumsum(gaps_of)
    position -= np.repeat(np.r_[0, position[ends[:-1] - 1]], gaps_of) + 1
    inside = position < size
    word = np.repeat(np.arange(draw.rate.size), gaps_of)[inside]
    pk = start + position[inside]
    tf = np.where(rng.random(pk.size) < draw.more[word], 2, 1).astype(np.uint16)
    occurrence_word = np.repeat(word, tf)
    signature = draw.centres[occurrence_word] ^ flip_noise(
        occurrence_word.size, draw.flip_probability, rng
    )
    mine = (pk >= lo) & (pk < hi)
    return word[mine], pk[mine], tf[mine], signature[np.repeat(mine, tf)]


def draw_postings(draw: PostingDraw, lo: int, hi: int) -> Postings:
    """The postings of the pks `lo ≤ pk < hi` of the query's words, as one index reads them:
    `word_index` `(P,) int32` into the query's words (ascending), `image_pks` `(P,) int64`
    global pks ascending within a word, `tfs` `(P,) uint16`, `signatures` `(Σ tfs,) uint64`.
    The same postings whatever the pks are cut into (see the module docstring)."""
    if not draw.rate.size:
        return Postings.empty()
    first, end = lo // draw.block_images, -(-hi // draw.block_images)
    parts = [_block_postings(draw, b, lo, hi) for b in range(first, end)]
    word, pk, tf, signature = (np.concatenate(p) for p in zip(*parts, strict=True))
    order = np.argsort(word, kind="stable")  # by word, then block, then pk
    count = tf.astype(np.int64)
    occurrence_start = (np.cumsum(count) - count)[order]
    count = count[order]
    within = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)
    occurrence = np.repeat(occurrence_start, count) + within
    return Postings(word[order].astype(np.int32), pk[order], tf[order], signature[occurrence])


@dataclass(frozen=True, eq=False)
class CompactPostings:
    """One query's postings on a shard, coded as `storage.resident_postings` codes them: a
    row per word with postings, `row_words` `(R,) int32` (into the query's words), `lengths`
    `(R,) int64`; pks relative to the shard's first, Elias–Fano coded (`pack_pks`: `width`
    `(R,) uint8`, `row_bytes` `(R+1,) int64`, `stream` `uint8`); `tf8` `(P,) uint8` (every tf
    is below the resident escape, 255); `signatures` `(Σ tfs,) uint64`."""

    row_words: np.ndarray
    lengths: np.ndarray
    width: np.ndarray
    row_bytes: np.ndarray
    stream: np.ndarray
    tf8: np.ndarray
    signatures: np.ndarray

    @classmethod
    def pack(cls, postings: Postings, first_pk: int) -> CompactPostings:
        """`postings` of `draw_postings`, their pks made relative to `first_pk`."""
        rows = np.flatnonzero(np.r_[True, np.diff(postings.word_index) != 0])
        lengths = np.diff(np.r_[rows, postings.word_index.size]).astype(np.int64)
        if not postings.word_index.size:
            rows = lengths = np.zeros(0, np.int64)
        width, row_bytes, stream = pack_pks(
            np.asarray(postings.image_pks, np.int64) - first_pk, lengths
        )
        return cls(
            postings.word_index[rows].astype(np.int32),
            lengths,
            width,
            row_bytes,
            stream,
            np.asarray(postings.tfs).astype(np.uint8),
            np.asarray(postings.signatures, np.uint64),
        )

    @property
    def num_postings(self) -> int:
        return int(self.tf8.size)

    def decode(self) -> Postings:
        """Every row, as a resident read returns it: `image_pks` `(P,) int32` relative to the
        shard's first pk, the tfs and signatures gathered as `_Part.decode` gathers them."""
        pks = unpack_pks(
            self.stream, self.width, self.row_bytes[:-1], self.row_bytes[1:], self.lengths
        )
        rows = np.zeros(1, np.int64)  # one range each, gathered as a resident read gathers
        tfs = gather_ranges(self.tf8, rows, [self.tf8.size]).astype(np.uint16)
        signatures = gather_ranges(self.signatures, rows, [self.signatures.size])
        word_index = np.repeat(self.row_words, self.lengths)
        return Postings(word_index, pks, tfs, signatures)

    def memory(self) -> dict[str, int]:
        """Bytes held, by what they code: `image_pks`, `tfs`, `signatures`, `directory`."""
        directory = self.row_words.nbytes + self.lengths.nbytes + self.row_bytes.nbytes
        return {
            "image_pks": self.stream.nbytes + self.width.nbytes,
            "tfs": self.tf8.nbytes,
            "signatures": self.signatures.nbytes,
            "directory": directory,
        }
