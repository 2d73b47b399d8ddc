"""`IndexStore`: persistence of one index (catalogue, keypoints, codes, vocabulary, frozen
weighting, inverted file).

It wraps an SQLAlchemy engine (any URL; a plain path means SQLite in WAL mode). Every
write runs in one transaction that starts by bumping the index's write *generation*, so an
interrupted job leaves the index as it was after its last committed batch and readers can
tell that something changed. `IndexStore.read()` opens one read transaction, an
`IndexReader`: everything read through it comes from one snapshot of the index. Every
read method exists on both; on the store each call is its own short transaction.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager, contextmanager, nullcontext
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import (
    Connection,
    Integer,
    LargeBinary,
    Text,
    bindparam,
    cast,
    delete,
    func,
    insert,
    literal,
    select,
    update,
)
from sqlalchemy.exc import ArgumentError, DatabaseError, NoSuchModuleError, OperationalError

from viewfinder.storage import inverted_file
from viewfinder.storage.catalogue import (
    ImageRecord,
    MetadataError,
    NewImage,
    check_storable,
    is_storable_image_id,
    is_storable_text,
    metadata_problem,
)
from viewfinder.storage.database import (
    FaultKind,
    database_url,
    insert_many,
    masked_url,
    open_engine,
    sqlite_file,
    storage_fault,
    upsert,
    write_transaction,
)
from viewfinder.storage.keypoint_store import (
    MAX_WORDS,
    pack_keypoints,
    repack_version_2,
    repack_version_4,
    unpack_keypoints,
)
from viewfinder.storage.schema import (
    descriptor_codes,
    images,
    keypoints,
    meta,
    metadata,
    thumbnails,
    weighting,
)
from viewfinder.storage.vocabulary_store import VocabularyArtifact, load_vocabulary, save_vocabulary

#: Version of the table layout; an older index is upgraded when opened for writing, any
#: other version is refused. 3: `postings.signatures` (Hamming embedding), quantised keypoints.
#: 4: no `word_stats` table (document frequencies are counted from the postings at `prepare`).
#: 5: one-byte term counts in the postings (`inverted_file.encode_tfs`), 9-byte keypoint records.
SCHEMA_VERSION = 5
#: Meta key of the generation at which readers must reload everything (weighting frozen
#: again, or deleted rows purged) instead of catching up incrementally.
EPOCH_KEY = "epoch"

#: Largest value of a signed 64-bit SQL integer (PostgreSQL's `bigint`, SQLite's INTEGER):
#: page offsets and sizes a caller gives are clamped to it, since a larger one is an error on both.
MAX_SQL_INTEGER = 2**63 - 1
#: Largest value of an `Integer` column on PostgreSQL (`integer`, 32 bits): generations
#: and pks compared with those columns are clamped to it (none stored is larger).
MAX_INTEGER_COLUMN = 2**31 - 1

#: `(l1, l2)` norms of each image of a batch, given the weighting frozen in the index
#: (None before the first `prepare`); called inside the batch's write transaction.
NormsFunction = Callable[["StoredWeighting | None"], Sequence[tuple[float, float]]]


def _upgrade_2_to_3(conn: Connection, batch: int = 2000) -> None:
    """Schema 2 → 3: postings gain a nullable `signatures` column (old rows have none) and
    keypoint blobs are repacked in the quantised 10-byte layout."""
    blob = LargeBinary().compile(dialect=conn.dialect)
    conn.exec_driver_sql(f"ALTER TABLE postings ADD COLUMN signatures {blob}")
    _rewrite_keypoints(conn, repack_version_2, batch)


def _upgrade_3_to_4(conn: Connection) -> None:
    """Schema 3 → 4: the `word_stats` table of document frequencies kept up to date by every
    write is dropped; `prepare` counts them from the postings."""
    conn.exec_driver_sql("DROP TABLE IF EXISTS word_stats")


def _upgrade_4_to_5(conn: Connection, batch: int = 2000, words_per_pass: int = 20_000) -> None:
    """Schema 4 → 5: keypoint records lose a byte (24-bit words) and the term counts of the
    postings, `uint16` until now, take one byte where they fit (`inverted_file.encode_tfs`)."""
    _rewrite_keypoints(conn, repack_version_4, batch)
    inverted_file.recode_two_byte_tfs(conn, words_per_pass)


def _rewrite_keypoints(conn: Connection, repack: Callable[[bytes], bytes], batch: int) -> None:
    """Replace every keypoint blob by `repack(blob)`, `batch` images at a time."""
    last = -1
    while True:
        rows = conn.execute(
            select(keypoints.c.image_pk, keypoints.c.data)
            .where(keypoints.c.image_pk > last)
            .order_by(keypoints.c.image_pk)
            .limit(batch)
        ).all()
        if not rows:
            return
        conn.execute(
            update(keypoints).where(keypoints.c.image_pk == bindparam("pk")),
            [{"pk": pk, "data": repack(data)} for pk, data in rows],
        )
        last = rows[-1][0]


#: Upgrade from schema version `v` to `v + 1`, run inside one write transaction.
_UPGRADES: dict[int, Callable[[Connection], None]] = {
    2: _upgrade_2_to_3,
    3: _upgrade_3_to_4,
    4: _upgrade_4_to_5,
}


def _batch_signatures(batch: Sequence[NewImage]) -> np.ndarray | None:
    """The batch's `(N,) uint64` signatures in keypoint order, or None unless every image
    has them (a segment's postings either all carry signatures or none do)."""
    if not batch or any(im.signatures is None for im in batch):
        return None
    parts = []
    for im in batch:
        signatures = np.asarray(im.signatures)
        if signatures.dtype != np.uint64 or signatures.shape != (len(im.words),):
            raise ValueError(
                f"signatures {signatures.dtype}{signatures.shape} of {im.image_id!r} do not "
                f"match its {len(im.words)} keypoints"
            )
        parts.append(signatures)
    return np.concatenate(parts)


class IndexStoreError(RuntimeError):
    """The index cannot be used (wrong schema version, missing vocabulary…)."""


@dataclass(frozen=True)
class StoredWeighting:
    """The weighting frozen by the last `prepare`: `idf` `(num_words,) float32`."""

    idf: np.ndarray
    num_images: int  # live images when it was frozen
    generation: int  # write generation that froze it


@dataclass(frozen=True)
class ImageRows:
    """Per-image scoring state, `(n,)` arrays in pk order."""

    pks: np.ndarray  # int64
    norm_l1: np.ndarray  # float64
    norm_l2: np.ndarray  # float64
    deleted: np.ndarray  # bool


def _get_meta(conn: Connection, key: str) -> str | None:
    if not is_storable_text(key):
        return None  # no such key can have been stored
    return conn.execute(select(meta.c.value).where(meta.c.key == key)).scalar()


def _set_meta(conn: Connection, key: str, value: str) -> None:
    if not (is_storable_text(key) and is_storable_text(value)):
        raise ValueError(
            f"meta value {key!r} = {value!r} cannot be stored: it must be valid Unicode without NUL"
        )
    upsert(conn, meta, {"key": key, "value": value}, {"value": value})


def _sql_integer(value: int, largest: int = MAX_SQL_INTEGER) -> int:
    """`value` (an offset, size, generation or pk, ≥ 0) clamped to `largest`: a larger
    bound parameter is an error on both backends (SQLite past 64 bits, PostgreSQL past its
    column type), where it could only mean "past everything stored"."""
    if value < 0:
        raise ValueError(f"{value} is negative")
    return min(int(value), largest)


def _live_count(conn: Connection) -> int:
    return int(
        conn.execute(
            select(func.count()).select_from(images).where(images.c.deleted.is_(False))
        ).scalar_one()
    )


def _in_chunks(values: Sequence[int], size: int = 5000) -> Iterator[list[int]]:
    for start in range(0, len(values), size):
        yield [int(v) for v in values[start : start + size]]


class _Reads:
    """The read methods, over the connection that `_connection` provides."""

    def _connection(self) -> AbstractContextManager[Connection]:
        raise NotImplementedError

    def get_meta(self, key: str) -> str | None:
        with self._connection() as conn:
            return _get_meta(conn, key)

    def generation(self) -> int:
        """A counter that changes with every committed write; readers poll it to refresh."""
        return int(self.get_meta("generation") or 0)

    def epoch(self) -> int:
        """The generation of the last write after which readers must reload everything."""
        return int(self.get_meta(EPOCH_KEY) or 0)

    def load_vocabulary(self) -> VocabularyArtifact | None:
        with self._connection() as conn:
            return load_vocabulary(conn)

    def stored_weighting(self) -> StoredWeighting | None:
        """The weighting frozen by the last `prepare`, or None before the first."""
        with self._connection() as conn:
            row = conn.execute(
                select(weighting.c.idf, weighting.c.num_images, weighting.c.generation).where(
                    weighting.c.id == 1
                )
            ).first()
        if row is None:
            return None
        return StoredWeighting(np.frombuffer(row[0], "<f4").copy(), int(row[1]), int(row[2]))

    def count_images(self) -> int:
        with self._connection() as conn:
            return _live_count(conn)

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
            for chunk in _in_chunks(pks):
                query = select(images).where(images.c.pk.in_(chunk))
                if live_only:
                    query = query.where(images.c.deleted.is_(False))
                out.update({r.pk: ImageRecord.from_row(r) for r in conn.execute(query)})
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

    def keypoints(self, pks: Sequence[int]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """Geometry `(N, 4) float32` and words `(N,) int32` of each image in `pks`."""
        out = {}
        with self._connection() as conn:
            for chunk in _in_chunks(pks):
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

    def descriptor_codes(self, pks: Sequence[int]) -> dict[int, np.ndarray]:
        """Descriptor codes `(N, width) int8` (bytes per feature) of each image in `pks` that has them."""
        out = {}
        with self._connection() as conn:
            for chunk in _in_chunks(pks):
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
            for chunk in _in_chunks(pks):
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

    def num_segments(self) -> int:
        with self._connection() as conn:
            return inverted_file.num_segments(conn)


class IndexReader(_Reads):
    """Reads inside one read transaction: one consistent snapshot of the index."""

    def __init__(self, conn: Connection) -> None:
        self._conn = conn

    def _connection(self) -> AbstractContextManager[Connection]:
        return nullcontext(self._conn)


class IndexStore(_Reads):
    """Persistence of one index: catalogue, keypoints, vocabulary, weighting, inverted file."""

    def __init__(self, location: str | Path, create: bool = True, upgrade: bool = False) -> None:
        """Open the index at `location`; `create` makes it (or its missing tables) when
        absent. An older schema is upgraded in place when `create` or `upgrade`, refused
        otherwise: opening with neither only reads, so a search never writes to the index."""
        self.url = database_url(location)
        try:
            path = sqlite_file(self.url)
        except (ArgumentError, ValueError) as exc:
            raise IndexStoreError(
                f"{self.display_url} is not a usable database URL: {exc}"
            ) from exc
        if not create and path is not None and not path.exists():
            raise IndexStoreError(f"no index at {location}")
        try:
            self.engine = open_engine(location, create=create)  # an upgrade creates no table
        except DatabaseError as exc:
            raise self._open_error(exc, path) from exc
        except (ArgumentError, NoSuchModuleError, ValueError) as exc:  # a URL SQLAlchemy cannot use
            raise IndexStoreError(
                f"{self.display_url} is not a usable database URL: {exc}"
            ) from exc
        except ImportError as exc:  # the URL's driver is not installed
            raise IndexStoreError(
                f"cannot open {self.display_url}: {exc} (for PostgreSQL, install "
                "viewfinder[postgres])"
            ) from exc
        try:
            with write_transaction(self.engine) if create else self.engine.connect() as conn:
                if create:  # a new index gets this program's version, once however many open it
                    upsert(
                        conn, meta, {"key": "schema_version", "value": str(SCHEMA_VERSION)}, None
                    )
                version = _get_meta(conn, "schema_version")
        except DatabaseError as exc:
            self.engine.dispose()
            raise self._open_error(exc, path) from exc
        if version is None and not create:
            self.engine.dispose()
            raise IndexStoreError(f"{self.display_url} is not a Viewfinder index")
        if version is not None and int(version) in _UPGRADES and (create or upgrade):
            with write_transaction(self.engine) as conn:
                # Serialised with every writer, another process's upgrade included: the
                # version is read again under the lock, so each step runs once.
                self._bump_generation(conn)
                version = _get_meta(conn, "schema_version")
                for step in range(int(version), SCHEMA_VERSION):
                    _UPGRADES[step](conn)
                _set_meta(conn, "schema_version", str(SCHEMA_VERSION))
        elif version is not None and int(version) in _UPGRADES:
            self.engine.dispose()
            raise IndexStoreError(
                f"index schema version {version} is older than this program's "
                f"({SCHEMA_VERSION}): run `viewfinder prepare` on it once to upgrade it"
            )
        elif version is not None and int(version) != SCHEMA_VERSION:
            self.engine.dispose()
            raise IndexStoreError(
                f"index schema version {version} is not supported "
                f"(this program reads version {SCHEMA_VERSION}); rebuild the index"
            )

    def _open_error(self, exc: DatabaseError, path: Path | None) -> IndexStoreError:
        """What opening failed on, in words (the URL masked, as everywhere)."""
        if isinstance(exc, OperationalError) and path is None:
            # A server: most often it cannot be reached, or refuses the login.
            return IndexStoreError(f"cannot open the index at {self.display_url}: {exc.orig}")
        fault = storage_fault(exc)
        unwritable = (
            path is not None
            and path.exists()
            and not (os.access(path, os.W_OK) and os.access(path.parent, os.W_OK))
        )
        if unwritable or (fault is not None and fault.kind is FaultKind.READ_ONLY):
            detail = fault.detail if fault else exc.orig
            return IndexStoreError(
                f"the index at {self.display_url} cannot be written ({detail}): "
                "it can be searched, but building, adding or preparing needs write access to it "
                "and to its folder"
            )
        if fault is not None and fault.kind is not FaultKind.UNAVAILABLE:
            return IndexStoreError(f"cannot open the index at {self.display_url}: {fault.detail}")
        return IndexStoreError(f"{self.display_url} is not a Viewfinder index: {exc.orig}")

    def close(self) -> None:
        self.engine.dispose()

    @property
    def display_url(self) -> str:
        """The URL with any password masked, for messages and logs."""
        return masked_url(self.url)

    @contextmanager
    def _connection(self) -> Iterator[Connection]:
        with self.engine.connect() as conn:
            yield conn

    @contextmanager
    def read(self) -> Iterator[IndexReader]:
        """One read transaction; every read through the reader sees the same snapshot."""
        with self.engine.connect() as conn:
            if conn.dialect.name == "postgresql":
                conn = conn.execution_options(
                    isolation_level="REPEATABLE READ", postgresql_readonly=True
                )
            with conn.begin():
                yield IndexReader(conn)

    # -- writing ---------------------------------------------------------------------
    _get_meta = staticmethod(_get_meta)  # a seam for tests that interleave two writers

    def _bump_generation(self, conn: Connection) -> int:
        # The first statement of every write transaction, and a write: it takes SQLite's
        # write lock, and PostgreSQL's lock on the generation row, before anything is read,
        # so concurrent writers are serialised and get distinct values. (Writes therefore
        # run in PostgreSQL's default READ COMMITTED: each statement after it sees what
        # the previous writer committed.)
        upsert(
            conn,
            meta,
            {"key": "generation", "value": "1"},
            {"value": cast(cast(meta.c.value, Integer) + 1, Text)},
        )
        return int(self._get_meta(conn, "generation") or 0)

    def set_meta(self, key: str, value: str) -> None:
        with self.engine.begin() as conn:
            self._bump_generation(conn)
            _set_meta(conn, key, value)

    def save_vocabulary(
        self, artifact: VocabularyArtifact, settings: dict[str, str] | None = None
    ) -> None:
        """Store the vocabulary, and with it the `settings` meta values that must never
        disagree with it (how the images are extracted and weighted), in one transaction."""
        if artifact.num_words > MAX_WORDS:
            raise IndexStoreError(
                f"a vocabulary of {artifact.num_words} words is larger than an index "
                f"can hold ({MAX_WORDS}); train a smaller tree"
            )
        with self.engine.begin() as conn:
            self._bump_generation(conn)
            if _live_count(conn) > 0:
                raise IndexStoreError(
                    "the index already holds images quantised with another "
                    "vocabulary; build a new index to change it"
                )
            save_vocabulary(conn, artifact)
            conn.execute(delete(weighting))  # a weighting frozen for another vocabulary
            for key, value in (settings or {}).items():
                _set_meta(conn, key, value)

    def add_images(
        self, batch: Sequence[NewImage], norms: Sequence[tuple[float, float]] | NormsFunction
    ) -> list[int]:
        """Add (or replace, by `image_id`) a batch of images in one transaction.

        `norms[i]` is `(l1, l2)` of image i's weighted word vector, or a function giving
        them from the stored weighting, called inside the transaction (so a concurrent
        `prepare` can never leave the batch weighted by another idf). Returns internal pks.
        """
        if not batch:
            return []
        for im in batch:
            check_storable(im)
        last = {im.image_id: i for i, im in enumerate(batch)}  # a repeated id: the last wins
        keep = sorted(last.values())
        batch = [batch[i] for i in keep]
        now = datetime.now(timezone.utc)
        with self.engine.begin() as conn:
            segment = self._bump_generation(conn)
            if callable(norms):
                norms = norms(self._stored_weighting(conn))
            elif len(keep) < len(norms):
                norms = [norms[i] for i in keep]
            self._delete_live(conn, [im.image_id for im in batch], segment)
            # One multi-row INSERT … RETURNING, the pks in the batch's order.
            rows = [
                dict(
                    image_id=im.image_id,
                    source_path=im.source_path,
                    width=int(im.width),
                    height=int(im.height),
                    num_features=int(len(im.words)),
                    metadata=im.metadata or {},
                    added_at=now,
                    added_generation=segment,
                    deleted=False,
                    norm_l1=float(l1),
                    norm_l2=float(l2),
                )
                for im, (l1, l2) in zip(batch, norms)
            ]
            pks = [
                int(pk)
                for pk in conn.execute(
                    insert(images).returning(images.c.pk, sort_by_parameter_order=True), rows
                ).scalars()
            ]
            insert_many(
                conn,
                keypoints,
                [
                    (
                        pk,
                        pack_keypoints(
                            np.asarray(im.keypoints, np.float32), np.asarray(im.words, np.int32)
                        ),
                    )
                    for pk, im in zip(pks, batch)
                ],
            )
            coded = []
            for pk, im in zip(pks, batch):
                if im.codes is None:
                    continue
                codes = np.ascontiguousarray(im.codes, np.int8)
                if codes.ndim != 2 or codes.shape[0] != len(im.words):
                    raise ValueError(
                        f"codes {codes.shape} of {im.image_id!r} do not match its "
                        f"{len(im.words)} keypoints"
                    )
                coded.append((pk, codes))
            if coded:
                insert_many(
                    conn, descriptor_codes, [(pk, c.shape[1], c.tobytes()) for pk, c in coded]
                )
            thumbs = [
                {"image_pk": pk, "jpeg": im.thumbnail_jpeg}
                for pk, im in zip(pks, batch)
                if im.thumbnail_jpeg
            ]
            if thumbs:
                conn.execute(insert(thumbnails), thumbs)
            all_words = np.concatenate([np.asarray(im.words, np.int64) for im in batch])
            all_pks = np.concatenate(
                [np.full(len(im.words), pk, np.int64) for pk, im in zip(pks, batch)]
            )
            if all_words.size:
                grouped = inverted_file.group_postings(all_pks, all_words, _batch_signatures(batch))
                inverted_file.write_segment(conn, segment, grouped)
            return pks

    def delete_image(self, image_id: str) -> bool:
        """Remove an image from every future result; False when it is not indexed."""
        if not is_storable_image_id(image_id):
            return False  # no image has that id: nothing to write
        with self.engine.begin() as conn:
            generation = self._bump_generation(conn)
            return self._delete_live(conn, [image_id], generation) > 0

    def update_metadata(self, image_id: str, metadata: dict[str, Any]) -> ImageRecord | None:
        """Replace the metadata of the live image `image_id` (checked as adds check it:
        `MetadataError` when it cannot be stored); its record as updated, or None when it
        is not indexed. A write like any other: it moves the generation."""
        problem = metadata_problem(metadata)
        if problem:
            raise MetadataError(f"metadata of {image_id!r} cannot be stored: {problem}")
        if not is_storable_image_id(image_id):
            return None
        with self.engine.begin() as conn:
            self._bump_generation(conn)
            changed = conn.execute(
                update(images)
                .where(images.c.image_id == image_id, images.c.deleted.is_(False))
                .values(metadata=metadata)
            ).rowcount
            if not changed:
                return None
            row = conn.execute(
                select(images).where(images.c.image_id == image_id, images.c.deleted.is_(False))
            ).first()
            return ImageRecord.from_row(row) if row else None

    @staticmethod
    def _delete_live(conn: Connection, image_ids: Sequence[str], generation: int) -> int:
        image_ids = [i for i in image_ids if is_storable_image_id(i)]  # no image has another id
        rows: list[int] = []
        for start in range(0, len(image_ids), 5000):
            rows += (
                conn.execute(
                    select(images.c.pk).where(
                        images.c.image_id.in_(list(image_ids[start : start + 5000])),
                        images.c.deleted.is_(False),
                    )
                )
                .scalars()
                .all()
            )
        if not rows:
            return 0
        conn.execute(
            update(images)
            .where(images.c.pk.in_(rows))
            .values(deleted=True, deleted_generation=generation)
        )
        return len(rows)

    @staticmethod
    def _stored_weighting(conn: Connection) -> StoredWeighting | None:
        return IndexReader(conn).stored_weighting()

    def freeze_weighting(
        self,
        num_words: int,
        make_idf: Callable[[np.ndarray, int], np.ndarray],
        image_norms: Callable[[np.ndarray, np.ndarray], tuple[float, float]],
    ) -> StoredWeighting:
        """Freeze a new weighting and renormalise every live image with it, in one transaction.

        `make_idf(df (num_words,) int64, num_images) → (num_words,) idf` and
        `image_norms(words (N,) int32, idf) → (l1, l2)` are the weighting's mathematics;
        the store gives them the document frequencies and words as of this transaction.
        """
        with self.engine.begin() as conn:
            generation = self._bump_generation(conn)
            reader = IndexReader(conn)
            num_images = _live_count(conn)
            word_idf = np.asarray(
                make_idf(reader.all_document_frequencies(num_words), num_images), "<f4"
            )
            rows = [
                {"b_pk": int(pk), "b_l1": l1, "b_l2": l2}
                for pk, words in reader.iter_image_words()
                for l1, l2 in [image_norms(words, word_idf)]
            ]
            stmt = (
                update(images)
                .where(images.c.pk == bindparam("b_pk"))
                .values(norm_l1=bindparam("b_l1"), norm_l2=bindparam("b_l2"))
            )
            for start in range(0, len(rows), 50_000):
                conn.execute(stmt, rows[start : start + 50_000])
            conn.execute(delete(weighting))
            conn.execute(
                insert(weighting).values(
                    id=1,
                    generation=generation,
                    num_images=num_images,
                    idf=word_idf.tobytes(),
                    created_at=datetime.now(timezone.utc),
                )
            )
            _set_meta(conn, EPOCH_KEY, str(generation))
        return StoredWeighting(word_idf.astype(np.float32), num_images, generation)

    def compact(self) -> None:
        """Merge posting segments into one row per word, purge deleted images (their
        postings, keypoints, codes, thumbnails and records) and give the space back."""
        with self.engine.begin() as conn:
            generation = self._bump_generation(conn)
            live = np.array(
                conn.execute(
                    select(images.c.pk).where(images.c.deleted.is_(False)).order_by(images.c.pk)
                )
                .scalars()
                .all(),
                np.int64,
            )
            inverted_file.compact(conn, live)
            dead = (
                conn.execute(select(images.c.pk).where(images.c.deleted.is_(True))).scalars().all()
            )
            for chunk in _in_chunks(dead):
                for table in (keypoints, descriptor_codes, thumbnails):
                    conn.execute(delete(table).where(table.c.image_pk.in_(chunk)))
                conn.execute(delete(images).where(images.c.pk.in_(chunk)))
            _set_meta(conn, EPOCH_KEY, str(generation))
        self._return_free_space()

    def _return_free_space(self) -> None:
        if self.engine.dialect.name != "sqlite":
            return  # PostgreSQL's autovacuum reclaims dead tuples itself
        raw = self.engine.raw_connection()
        try:
            # `executescript` steps a statement to its end: the driver's `execute` would stop
            # `incremental_vacuum` after its first freed page.
            raw.driver_connection.executescript(
                "PRAGMA incremental_vacuum; PRAGMA wal_checkpoint(TRUNCATE);"
            )
        finally:
            raw.close()

    def size_bytes(self) -> int | None:
        """Bytes on disk: the SQLite file plus its WAL, or on PostgreSQL the index's tables
        with their indexes and TOAST data (`pg_total_relation_size`); None for in-memory
        SQLite and other servers."""
        if self.engine.dialect.name == "postgresql":
            sizes = [
                func.pg_total_relation_size(literal(table.name)) for table in metadata.sorted_tables
            ]
            with self.engine.connect() as conn:
                return int(conn.execute(select(sum(sizes[1:], sizes[0]))).scalar_one())
        path = sqlite_file(self.url)
        if path is None:
            return None
        return sum(p.stat().st_size for p in (path, Path(f"{path}-wal")) if p.exists())

    def describe(self) -> dict[str, Any]:
        return {
            "url": self.display_url,
            "images": self.count_images(),
            "features": self.count_features(),
            "segments": self.num_segments(),
            "bytes": self.size_bytes(),
        }
