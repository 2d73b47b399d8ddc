"""Reads of one index. `IndexReads` holds every read method, over a connection its subclass
provides: `IndexReader` runs them all inside one read transaction, so everything read through
it comes from one snapshot of the index, and `IndexStore` (`viewfinder.storage.index_store`,
which re-exports the names defined here) runs each call as its own short transaction.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass

import numpy as np
from sqlalchemy import Connection, func, select

from viewfinder.storage import inverted_file
from viewfinder.storage.catalogue import ImageRecord, is_storable_image_id, is_storable_text
from viewfinder.storage.inverted_file import in_chunks
from viewfinder.storage.keypoint_store import unpack_keypoints
from viewfinder.storage.resident_features import ResidentFeatures
from viewfinder.storage.schema import (
    descriptor_codes,
    images,
    keypoints,
    meta,
    thumbnails,
    weighting,
)
from viewfinder.storage.vocabulary_store import VocabularyArtifact, load_vocabulary

#: Meta key of the generation at which readers must reload everything (weighting frozen
#: again, or deleted rows purged) instead of catching up incrementally.
EPOCH_KEY = "epoch"
#: Meta key of the generation of the last write that rewrote posting rows (a compaction).
POSTINGS_EPOCH_KEY = "postings_epoch"

#: Largest value of a signed 64-bit SQL integer (PostgreSQL's `bigint`, SQLite's INTEGER):
#: page offsets and sizes a caller gives are clamped to it, since a larger one is an error
#: on both.
MAX_SQL_INTEGER = 2**63 - 1
#: Largest value of an `Integer` column on PostgreSQL (`integer`, 32 bits): generations
#: and pks compared with those columns are clamped to it (none stored is larger).
MAX_INTEGER_COLUMN = 2**31 - 1


@dataclass(frozen=True)
class StoredWeighting:
    """The weighting frozen by the last `prepare`: `idf` `(num_words,) float32`, and the
    images' `hub_factors` `(n,) float32` by pk when they were measured after it."""

    idf: np.ndarray
    num_images: int  # live images when it was frozen
    generation: int  # write generation that froze it
    hub_factors: np.ndarray | None = None


@dataclass(frozen=True)
class ImageRows:
    """Per-image scoring state, `(n,)` arrays in pk order."""

    pks: np.ndarray  # int64
    norm_l1: np.ndarray  # float64
    norm_l2: np.ndarray  # float64
    deleted: np.ndarray  # bool


def read_meta(conn: Connection, key: str) -> str | None:
    """The meta value of `key`, or None when there is none."""
    if not is_storable_text(key):
        return None  # no such key can have been stored
    return conn.execute(select(meta.c.value).where(meta.c.key == key)).scalar()


def _sql_integer(value: int, largest: int = MAX_SQL_INTEGER) -> int:
    """`value` (an offset, size, generation or pk, ≥ 0) clamped to `largest`: a larger
    bound parameter is an error on both backends (SQLite past 64 bits, PostgreSQL past its
    column type), where it could only mean "past everything stored"."""
    if value < 0:
        raise ValueError(f"{value} is negative")
    return min(int(value), largest)


def live_count(conn: Connection) -> int:
    """The number of images not deleted."""
    return int(
        conn.execute(
            select(func.count()).select_from(images).where(images.c.deleted.is_(False))
        ).scalar_one()
    )


class IndexReads:
    """The read methods, over the connection that `_connection` provides. `resident`, when
    set, is an in-memory copy of the images' keypoints and codes that `keypoints` and
    `descriptor_codes` answer from first."""

    resident: ResidentFeatures | None = None

    def _connection(self) -> AbstractContextManager[Connection]:
        raise NotImplementedError

    def get_meta(self, key: str) -> str | None:
        with self._connection() as conn:
            return read_meta(conn, key)

    def generation(self) -> int:
        """A counter that changes with every committed write; readers poll it to refresh."""
        return int(self.get_meta("generation") or 0)

    def epoch(self) -> int:
        """The generation of the last write after which readers must reload everything."""
        return int(self.get_meta(EPOCH_KEY) or 0)

    def postings_epoch(self) -> int:
        """The generation of the last write that rewrote posting rows (a compaction), after
        which a copy of the inverted file in memory must be loaded again; a new weighting
        or new hub factors move `epoch` but not this. An index written before this was
        kept answers its `epoch`."""
        stored = self.get_meta(POSTINGS_EPOCH_KEY)
        return int(stored) if stored is not None else self.epoch()

    def load_vocabulary(self) -> VocabularyArtifact | None:
        with self._connection() as conn:
            return load_vocabulary(conn)

    def stored_weighting(self) -> StoredWeighting | None:
        """The weighting frozen by the last `prepare`, or None before the first."""
        with self._connection() as conn:
            row = conn.execute(
                select(
                    weighting.c.idf,
                    weighting.c.num_images,
                    weighting.c.generation,
                    weighting.c.hub_factors,
                ).where(weighting.c.id == 1)
            ).first()
        if row is None:
            return None
        hubs = None if row[3] is None else np.frombuffer(row[3], "<f4").copy()
        return StoredWeighting(np.frombuffer(row[0], "<f4").copy(), int(row[1]), int(row[2]), hubs)

    def count_images(self) -> int:
        with self._connection() as conn:
            return live_count(conn)

    def count_features(self) -> int:
        with self._connection() as conn:
            return int(
                conn.execute(
                    select(func.coalesce(func.sum(images.c.num_features), 0)).where(
                        images.c.deleted.is_(False)
                    )
                ).scalar_one()
            )

    def count_changes_since(self, generation: int) -> tuple[int, int]:
        """`(added, deleted)`: images added and deleted (replacements count in both) by
        writes after `generation`; both count rows that are still stored."""
        generation = _sql_integer(generation, MAX_INTEGER_COLUMN)
        with self._connection() as conn:
            deleted = conn.execute(
                select(func.count())
                .select_from(images)
                .where(images.c.deleted_generation > generation)
            ).scalar_one()
            added = conn.execute(
                select(func.count())
                .select_from(images)
                .where(images.c.added_generation > generation)
            ).scalar_one()
        return int(added), int(deleted)

    def live_image_ids(self) -> set[str]:
        with self._connection() as conn:
            return set(
                conn.execute(select(images.c.image_id).where(images.c.deleted.is_(False))).scalars()
            )

    def get_image(self, image_id: str) -> ImageRecord | None:
        """The live image `image_id`, or None (also for an id no image can have)."""
        if not is_storable_image_id(image_id):
            return None
        with self._connection() as conn:
            row = conn.execute(
                select(images).where(images.c.image_id == image_id, images.c.deleted.is_(False))
            ).first()
            return ImageRecord.from_row(row) if row else None

    def images_by_pk(self, pks: Sequence[int], live_only: bool = False) -> dict[int, ImageRecord]:
        """Records of `pks` (those still live only, when `live_only`)."""
        out: dict[int, ImageRecord] = {}
        with self._connection() as conn:
            for chunk in in_chunks(pks):
                query = select(images).where(images.c.pk.in_(chunk))
                if live_only:
                    query = query.where(images.c.deleted.is_(False))
                out.update({r.pk: ImageRecord.from_row(r) for r in conn.execute(query)})
        return out

    def image_sizes(self, pks: Sequence[int]) -> dict[int, tuple[int, int]]:
        """`(width, height)` px of the live images among `pks`: what verification needs of
        a record, read without the rest of it."""
        out: dict[int, tuple[int, int]] = {}
        with self._connection() as conn:
            for chunk in in_chunks(pks):
                query = select(images.c.pk, images.c.width, images.c.height).where(
                    images.c.pk.in_(chunk), images.c.deleted.is_(False)
                )
                out.update({pk: (width, height) for pk, width, height in conn.execute(query)})
        return out

    def list_images(self, offset: int = 0, limit: int = 100) -> list[ImageRecord]:
        """Live images `offset … offset + limit` (any sizes ≥ 0) in pk order."""
        with self._connection() as conn:
            rows = conn.execute(
                select(images)
                .where(images.c.deleted.is_(False))
                .order_by(images.c.pk)
                .offset(_sql_integer(offset))
                .limit(_sql_integer(limit))
            ).all()
            return [ImageRecord.from_row(r) for r in rows]

    def thumbnail(self, image_id: str) -> bytes | None:
        if not is_storable_image_id(image_id):
            return None
        with self._connection() as conn:
            return conn.execute(
                select(thumbnails.c.jpeg)
                .join(images, images.c.pk == thumbnails.c.image_pk)
                .where(images.c.image_id == image_id, images.c.deleted.is_(False))
            ).scalar()

    def thumbnails(self, pks: Sequence[int]) -> dict[int, bytes]:
        """The JPEG thumbnail of each image in `pks` that has one, by pk."""
        out: dict[int, bytes] = {}
        with self._connection() as conn:
            for chunk in in_chunks(pks):
                rows = conn.execute(
                    select(thumbnails.c.image_pk, thumbnails.c.jpeg).where(
                        thumbnails.c.image_pk.in_(chunk)
                    )
                )
                out.update({int(pk): bytes(jpeg) for pk, jpeg in rows})
        return out

    def keypoints(self, pks: Sequence[int]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """Geometry `(N, 4) float32` and words `(N,) int32` of each image in `pks`: from
        `resident` when it is set, the database for what it lacks (`read_keypoints`)."""
        if self.resident is not None:
            return self.resident.keypoints(pks, self.read_keypoints)
        return self.read_keypoints(pks)

    def descriptor_codes(self, pks: Sequence[int]) -> dict[int, np.ndarray]:
        """Descriptor codes `(N, width) int8` (`width` bytes per feature) of each image in
        `pks` that has them: from `resident` when it is set, the database for what it lacks
        (`read_descriptor_codes`)."""
        if self.resident is not None:
            return self.resident.descriptor_codes(pks, self.read_descriptor_codes)
        return self.read_descriptor_codes(pks)

    def read_keypoints(self, pks: Sequence[int]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """`keypoints`, read from the database."""
        out = {}
        with self._connection() as conn:
            for chunk in in_chunks(pks):
                out.update(
                    {
                        pk: unpack_keypoints(data)
                        for pk, data in conn.execute(
                            select(keypoints.c.image_pk, keypoints.c.data).where(
                                keypoints.c.image_pk.in_(chunk)
                            )
                        )
                    }
                )
        return out

    def read_descriptor_codes(self, pks: Sequence[int]) -> dict[int, np.ndarray]:
        """`descriptor_codes`, read from the database."""
        out = {}
        with self._connection() as conn:
            for chunk in in_chunks(pks):
                out.update(
                    {
                        pk: np.frombuffer(data, np.int8).reshape(-1, dims)
                        for pk, dims, data in conn.execute(
                            select(
                                descriptor_codes.c.image_pk,
                                descriptor_codes.c.dims,
                                descriptor_codes.c.data,
                            ).where(descriptor_codes.c.image_pk.in_(chunk))
                        )
                    }
                )
        return out

    def iter_live_pks(self, batch_size: int = 2000) -> Iterator[list[int]]:
        """The pks of every live image, ascending, `batch_size` at a time."""
        last = 0
        while True:
            with self._connection() as conn:
                pks = (
                    conn.execute(
                        select(images.c.pk)
                        .where(images.c.pk > last, images.c.deleted.is_(False))
                        .order_by(images.c.pk)
                        .limit(batch_size)
                    )
                    .scalars()
                    .all()
                )
            if not pks:
                return
            yield [int(pk) for pk in pks]
            last = pks[-1]

    def iter_image_words(self, batch_size: int = 2000) -> Iterator[tuple[int, np.ndarray]]:
        """`(pk, words (N,) int32)` of every live image, in pk order."""
        last = 0
        while True:
            with self._connection() as conn:
                rows = conn.execute(
                    select(keypoints.c.image_pk, keypoints.c.data)
                    .join(images, images.c.pk == keypoints.c.image_pk)
                    .where(keypoints.c.image_pk > last, images.c.deleted.is_(False))
                    .order_by(keypoints.c.image_pk)
                    .limit(batch_size)
                ).all()
            if not rows:
                return
            for pk, data in rows:
                yield pk, unpack_keypoints(data)[1]
            last = rows[-1][0]

    def image_rows(self, after_pk: int = 0) -> ImageRows:
        """Scoring state of the images with pk > `after_pk` (deleted ones included)."""
        after_pk = _sql_integer(after_pk, MAX_INTEGER_COLUMN)
        with self._connection() as conn:
            rows = conn.execute(
                select(images.c.pk, images.c.norm_l1, images.c.norm_l2, images.c.deleted)
                .where(images.c.pk > after_pk)
                .order_by(images.c.pk)
            ).all()
        arr = np.array([(r[0], r[1], r[2], float(r[3])) for r in rows], np.float64).reshape(-1, 4)
        return ImageRows(arr[:, 0].astype(np.int64), arr[:, 1], arr[:, 2], arr[:, 3].astype(bool))

    def deleted_since(self, generation: int) -> np.ndarray:
        """`(n,) int64` pks of the images deleted (or replaced) by writes after `generation`."""
        generation = _sql_integer(generation, MAX_INTEGER_COLUMN)
        with self._connection() as conn:
            return np.array(
                conn.execute(select(images.c.pk).where(images.c.deleted_generation > generation))
                .scalars()
                .all(),
                np.int64,
            )

    def replacing(self, pks: Sequence[int]) -> set[int]:
        """Those of `pks` whose write replaced a live image of the same id (the write that
        added them deleted it), as decided inside that write, whoever else wrote meanwhile
        (unless a purge, `compact`, removed the replaced row since)."""
        replaced = images.alias("replaced")
        out: set[int] = set()
        with self._connection() as conn:
            for chunk in in_chunks(pks):
                out.update(
                    conn.execute(
                        select(images.c.pk)
                        .join(
                            replaced,
                            (replaced.c.image_id == images.c.image_id)
                            & (replaced.c.deleted_generation == images.c.added_generation),
                        )
                        .where(images.c.pk.in_(chunk))
                        .distinct()
                    ).scalars()
                )
        return out

    def all_document_frequencies(self, num_words: int) -> np.ndarray:
        """`(num_words,) int64`: the number of live images each word occurs in, counted from
        the postings (`inverted_file.document_frequencies`)."""
        with self._connection() as conn:
            live = np.array(
                conn.execute(
                    select(images.c.pk).where(images.c.deleted.is_(False)).order_by(images.c.pk)
                )
                .scalars()
                .all(),
                np.int64,
            )
            return inverted_file.document_frequencies(conn, num_words, live)

    def document_frequencies(self, words: np.ndarray) -> np.ndarray:
        """`(W,) int64`: `all_document_frequencies` of `words`, in their order."""
        words = np.asarray(words, np.int64)
        if not words.size:
            return np.zeros(0, np.int64)
        return self.all_document_frequencies(int(words.max()) + 1)[words]

    def read_postings(self, words: np.ndarray) -> inverted_file.Postings:
        """See `inverted_file.read_postings`."""
        with self._connection() as conn:
            return inverted_file.read_postings(conn, words)

    def iter_posting_rows(
        self,
        words_per_pass: int = 50_000,
        after_segment: int | None = None,
        bytes_per_pass: int | None = None,
    ) -> Iterator[list]:
        """Every posting row (of the segments after `after_segment` alone, when given), in
        primary-key order, by ranges of word ids, over one connection
        (`inverted_file.iter_posting_rows`)."""
        if after_segment is not None:
            after_segment = _sql_integer(after_segment, MAX_INTEGER_COLUMN)
        with self._connection() as conn:
            yield from inverted_file.iter_posting_rows(
                conn, words_per_pass, after_segment, bytes_per_pass
            )

    def num_segments(self) -> int:
        with self._connection() as conn:
            return inverted_file.num_segments(conn)


class IndexReader(IndexReads):
    """Reads inside one read transaction: one consistent snapshot of the index."""

    def __init__(self, conn: Connection) -> None:
        self._conn = conn

    def _connection(self) -> AbstractContextManager[Connection]:
        return nullcontext(self._conn)
