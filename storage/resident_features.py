"""What verification reads of each image, held in memory: `ResidentFeatures`, the keypoints
(geometry and words, as `IndexReads.keypoints` decodes them) and the descriptor codes (as
`IndexReads.descriptor_codes` reads them) of images, by pk.

An image's keypoints and codes are written once, with the image, and never change: a
replaced image gets a new pk, and a pk is never given again (`schema.images`). So a copy
by pk needs no catching up: whatever state of the index a reader sees, the copy of an
image it holds is that image's row. An image added after the copy was loaded is read from
the database and kept, while the copy stays within its byte budget; one deleted is never
asked for again (its pk is no candidate) and is dropped at the next full load. Every array
held is read-only, so readers share them without a lock; the dictionaries are only ever
added to.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the reader imports this module to consult it
    from viewfinder.storage.index_reader import IndexReads

#: Bytes of memory one feature takes here: geometry `4 × float32`, its word `int32` and
#: a 16-byte descriptor code (the default width).
BYTES_PER_FEATURE = 36

Keypoints = tuple[np.ndarray, np.ndarray]


class ResidentFeatures:
    """Keypoints and descriptor codes by pk, at most `budget` bytes of them (0: no bound).

    `keypoints` and `descriptor_codes` answer as the reader's own methods do, reading
    through `read` (the database) only the pks not held, and keeping them while the budget
    allows."""

    def __init__(self, budget: int = 0) -> None:
        self.budget = budget
        self._keypoints: dict[int, Keypoints] = {}
        self._codes: dict[int, np.ndarray | None] = {}  # None: the image has no codes
        self._nbytes = 0
        self._lock = threading.Lock()  # guards `_nbytes` only

    @classmethod
    def load(cls, reader: IndexReads, budget: int = 0, batch_size: int = 2000) -> ResidentFeatures:
        """The keypoints and codes of every live image `reader` sees, in pk order, as far
        as `budget` bytes reach."""
        out = cls(budget)
        for pks in reader.iter_live_pks(batch_size):
            read_keypoints = reader.read_keypoints(pks)
            read_codes = reader.read_descriptor_codes(pks)
            coded = {pk: read_codes.get(pk) for pk in read_keypoints}
            if not out._keep(read_keypoints, coded):
                break
        return out

    @property
    def nbytes(self) -> int:
        """Bytes of the arrays held."""
        return self._nbytes

    def __len__(self) -> int:
        return len(self._keypoints)

    def keypoints(
        self, pks: Sequence[int], read: Callable[[Sequence[int]], dict[int, Keypoints]]
    ) -> dict[int, Keypoints]:
        """Geometry `(N, 4) float32` and words `(N,) int32` of each image of `pks` that has
        them: those held, then those `read` gives (kept, with their codes, when they fit)."""
        held = self._keypoints
        wanted = [int(pk) for pk in pks]
        out = {pk: held[pk] for pk in wanted if pk in held}
        missing = [pk for pk in wanted if pk not in out]
        if missing:
            found = read(missing)
            out.update(found)
            self._keep(found, {})
        return out

    def descriptor_codes(
        self, pks: Sequence[int], read: Callable[[Sequence[int]], dict[int, np.ndarray]]
    ) -> dict[int, np.ndarray]:
        """Descriptor codes `(N, width) int8` of each image of `pks` that has them: those
        held, then those `read` gives (kept when they fit)."""
        held = self._codes
        wanted = [int(pk) for pk in pks]
        out = {pk: held[pk] for pk in wanted if held.get(pk) is not None}
        unknown = [pk for pk in wanted if pk not in held]
        if unknown:
            found = read(unknown)
            out.update(found)
            self._keep({}, {pk: found.get(pk) for pk in unknown})
        return out

    def _keep(
        self, read_keypoints: dict[int, Keypoints], read_codes: dict[int, np.ndarray | None]
    ) -> bool:
        """Hold what was read, read-only, while the budget allows (a pk of `read_codes`
        with None: known to have no codes); False once it is spent."""
        size = sum(g.nbytes + w.nbytes for g, w in read_keypoints.values())
        size += sum(c.nbytes for c in read_codes.values() if c is not None)
        with self._lock:
            if self.budget and self._nbytes + size > self.budget:
                return False
            self._nbytes += size
        for pk, (geometry, words) in read_keypoints.items():
            geometry.flags.writeable = False
            words.flags.writeable = False
            self._keypoints[pk] = (geometry, words)
        for pk, codes in read_codes.items():
            self._codes[pk] = codes
        return True
