"""The per-image state a query needs, as one immutable snapshot of the index.

A query scores images with their norms, skips dead ones and weights words by the idf
the index froze at its last `prepare`. Those arrays are small (a few bytes per image) and
are kept in memory, in an `IndexSnapshot` that is never modified: a newer one is built
beside it and published by one reference assignment, so a query that took a snapshot
keeps a consistent view however many writes happen meanwhile. A new snapshot is built
from a reader inside the query's own read transaction, so the arrays and the postings the
query reads come from the same state of the index.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from viewfinder.storage.index_store import IndexReader, StoredWeighting


@dataclass(frozen=True, eq=False)
class IndexSnapshot:
    """Scoring state of an index at write generation `generation`.

    `norm_l1`, `norm_l2` `(P,) float64` and `alive` `(P,) bool` are indexed by image pk
    (`P` = largest pk + 1); `idf` is `(num_words,) float32`, the frozen weighting (ones
    before the first `prepare`: every word weighs the same until then). `hub_factor`
    `(P,) float64` divides each image's ranking score for its hubness
    (`viewfinder.service.search.hubness`; 1 where it was not measured).
    """

    generation: int
    epoch: int  # generation of the last prepare or purge (see `IndexStore.epoch`)
    weighting: StoredWeighting | None
    idf: np.ndarray
    norm_l1: np.ndarray
    norm_l2: np.ndarray
    alive: np.ndarray
    hub_factor: np.ndarray
    _damped: dict[bool, np.ndarray] = field(default_factory=dict, repr=False)

    @property
    def num_alive(self) -> int:
        return int(np.count_nonzero(self.alive))

    @property
    def num_images(self) -> int:
        """Live images when the idf was frozen (those its df count), else live images now."""
        return self.weighting.num_images if self.weighting is not None else self.num_alive

    def norms(self, l1: bool, damped: bool = True) -> np.ndarray:
        """`(P,) float64`: the images' L1 or L2 norms, times their hub factors when
        `damped` (a ranking divides by them)."""
        norms = self.norm_l1 if l1 else self.norm_l2
        if not damped:
            return norms
        if l1 not in self._damped:  # computed once per snapshot, not per query
            product = norms * self.hub_factor
            product.setflags(write=False)
            self._damped[l1] = product
        return self._damped[l1]


def idf_or_uniform(stored: StoredWeighting | None, num_words: int) -> np.ndarray:
    """The frozen idf `(num_words,) float32`, or equal weights for every word before the
    first `prepare`."""
    return stored.idf if stored is not None else np.ones(num_words, np.float32)


def _read_only(*arrays: np.ndarray) -> None:
    for a in arrays:
        a.setflags(write=False)


def load_snapshot(
    reader: IndexReader, num_words: int, previous: IndexSnapshot | None = None
) -> IndexSnapshot:
    """The snapshot of the index as `reader` sees it, reusing `previous` when it can.

    From `previous`, only images added after its largest pk and deletions after its
    generation are read; everything is read again when the weighting was frozen again or
    deleted rows were purged since (the index's epoch moved).

    Catching up by pk is exact whichever process wrote: writers are serialised by the
    index's generation row and take their pks inside that lock, so every image a later
    write adds has a pk past those of the writes committed before it (and pks are never
    reused, on either backend).
    """
    generation, epoch = reader.generation(), reader.epoch()
    if previous is not None and previous.generation == generation:
        return previous
    # A `previous` newer than the reader (published by a later transaction) cannot be
    # rolled back incrementally: read everything.
    incremental = (
        previous is not None and previous.epoch == epoch and previous.generation < generation
    )
    if previous is None or not incremental:
        weighting = reader.stored_weighting()
        idf = idf_or_uniform(weighting, num_words)
        if idf.shape != (num_words,):
            raise ValueError(f"the stored idf has {idf.shape[0]} words, the vocabulary {num_words}")
        norm_l1, norm_l2, alive, last_pk = np.zeros(1), np.zeros(1), np.zeros(1, bool), 0
    else:
        weighting, idf = previous.weighting, previous.idf
        norm_l1, norm_l2, alive = previous.norm_l1, previous.norm_l2, previous.alive
        last_pk = alive.size - 1
    rows = reader.image_rows(after_pk=last_pk)
    size = max(alive.size, int(rows.pks.max(initial=0)) + 1)
    new_l1, new_l2, new_alive = np.zeros(size), np.zeros(size), np.zeros(size, bool)
    new_l1[: alive.size], new_l2[: alive.size], new_alive[: alive.size] = norm_l1, norm_l2, alive
    new_l1[rows.pks], new_l2[rows.pks], new_alive[rows.pks] = (
        rows.norm_l1,
        rows.norm_l2,
        ~rows.deleted,
    )
    if previous is not None and incremental:
        deleted = reader.deleted_since(previous.generation)
        new_alive[deleted[deleted < size]] = False
    new_alive[0] = False  # pks start at 1
    hub = np.ones(size)
    factors = None if weighting is None else weighting.hub_factors
    if factors is not None:
        hub[: min(size, factors.size)] = factors[:size]
    _read_only(idf, new_l1, new_l2, new_alive, hub)
    return IndexSnapshot(generation, epoch, weighting, idf, new_l1, new_l2, new_alive, hub)
