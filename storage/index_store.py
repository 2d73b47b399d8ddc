"""`IndexStore`: persistence of one index (catalogue, keypoints, codes, vocabulary, frozen
weighting, inverted file): opening it, and every write.

It wraps an SQLAlchemy engine (any URL; a plain path means SQLite in WAL mode). Every
write runs in one transaction that starts by bumping the index's write *generation*, so an
interrupted job leaves the index as it was after its last committed batch and readers can
tell that something changed. `IndexStore.read()` opens one read transaction, an
`IndexReader` (`viewfinder.storage.index_reader`): everything read through it comes from
one snapshot of the index. Every read method exists on both; on the store each call is its
own short transaction. An index of an older schema is upgraded by
`viewfinder.storage.migrations` when opened for writing; the whole-index rewrites of
`prepare` are `viewfinder.storage.maintenance`'s.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import (
    Connection,
    Integer,
    Text,
    cast,
    delete,
    func,
    insert,
    literal,
    select,
    update,
)
from sqlalchemy.exc import ArgumentError, DatabaseError, NoSuchModuleError, OperationalError

from viewfinder.storage import inverted_file, maintenance
from viewfinder.storage.catalogue import (
    ImageRecord,
    MetadataError,
    NewImage,
    batch_column,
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
from viewfinder.storage.index_reader import (
    EPOCH_KEY,
    POSTINGS_EPOCH_KEY,
    ImageRows,
    IndexReader,
    IndexReads,
    StoredWeighting,
    live_count,
    read_meta,
)
from viewfinder.storage.keypoint_store import MAX_WORDS, pack_keypoints
from viewfinder.storage.migrations import SCHEMA_VERSION, is_upgradable, upgrade_schema
from viewfinder.storage.schema import (
    descriptor_codes,
    images,
    keypoints,
    meta,
    metadata,
    thumbnails,
    weighting,
)
from viewfinder.storage.vocabulary_store import VocabularyArtifact, save_vocabulary

# The names callers import from here, those defined in `index_reader` and `migrations`
# included.
__all__ = [
    "EPOCH_KEY",
    "POSTINGS_EPOCH_KEY",
    "SCHEMA_VERSION",
    "ImageRows",
    "IndexReader",
    "IndexStore",
    "IndexStoreError",
    "NormsFunction",
    "StoredWeighting",
]

#: `(l1, l2)` norms of each image of a batch, given the weighting frozen in the index
#: (None before the first `prepare`); called inside the batch's write transaction.
NormsFunction = Callable[["StoredWeighting | None"], Sequence[tuple[float, float]]]


class IndexStoreError(RuntimeError):
    """The index cannot be used (wrong schema version, missing vocabulary…)."""


def _set_meta(conn: Connection, key: str, value: str) -> None:
    """Store the meta value of `key`; ValueError when either cannot be stored."""
    if not (is_storable_text(key) and is_storable_text(value)):
        raise ValueError(
            f"meta value {key!r} = {value!r} cannot be stored: it must be valid Unicode without NUL"
        )
    upsert(conn, meta, {"key": key, "value": value}, {"value": value})


class IndexStore(IndexReads):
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
                version = read_meta(conn, "schema_version")
        except DatabaseError as exc:
            self.engine.dispose()
            raise self._open_error(exc, path) from exc
        if version is None and not create:
            self.engine.dispose()
            raise IndexStoreError(f"{self.display_url} is not a Viewfinder index")
        if version is not None and is_upgradable(int(version)) and (create or upgrade):
            with write_transaction(self.engine) as conn:
                # Serialised with every writer, another process's upgrade included: the
                # version is read again under the lock, so each step runs once.
                self._bump_generation(conn)
                upgrade_schema(conn, int(read_meta(conn, "schema_version")))
                _set_meta(conn, "schema_version", str(SCHEMA_VERSION))
        elif version is not None and is_upgradable(int(version)):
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
    def backend(self) -> str:
        """The database's dialect name: `sqlite` or `postgresql`."""
        return str(self.engine.dialect.name)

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
    _get_meta = staticmethod(read_meta)  # a seam for tests that interleave two writers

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
            if live_count(conn) > 0:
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
            if callable(norms):  # norms of the batch as given, repeated ids included
                norms = norms(IndexReader(conn).stored_weighting())
            if len(keep) < len(norms):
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
                for im, (l1, l2) in zip(batch, norms, strict=True)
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
                    for pk, im in zip(pks, batch, strict=True)
                ],
            )
            coded = []
            for pk, im in zip(pks, batch, strict=True):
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
                for pk, im in zip(pks, batch, strict=True)
                if im.thumbnail_jpeg
            ]
            if thumbs:
                conn.execute(insert(thumbnails), thumbs)
            all_words = np.concatenate([np.asarray(im.words, np.int64) for im in batch])
            all_pks = np.concatenate(
                [np.full(len(im.words), pk, np.int64) for pk, im in zip(pks, batch, strict=True)]
            )
            if all_words.size:
                grouped = inverted_file.group_postings(
                    all_pks,
                    all_words,
                    batch_column(batch, "signatures", np.uint64),
                    batch_column(batch, "geometry", np.uint16),
                )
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

    def freeze_weighting(
        self,
        num_words: int,
        make_idf: Callable[[np.ndarray, int], np.ndarray] | tuple[np.ndarray, int],
        image_norms: Callable[[np.ndarray, np.ndarray], tuple[float, float]],
    ) -> StoredWeighting:
        """Freeze a new weighting and renormalise every live image with it, in one transaction.

        `make_idf(df (num_words,) int64, num_images) → (num_words,) idf` and
        `image_norms(words (N,) int32, idf) → (l1, l2)` are the weighting's mathematics;
        the store gives them the document frequencies and words as of this transaction.
        `make_idf` may instead be a whole sharded collection's `(idf, num_images)`
        (`maintenance.freeze_weighting`). Every image row rewritten, the write-ahead log
        is folded back into the file (SQLite), as after a compaction.
        """
        with self._reloading_write() as (conn, generation):
            stored = maintenance.freeze_weighting(
                conn, generation, num_words, make_idf, image_norms
            )
        maintenance.return_free_space(self.engine)
        return stored

    @contextmanager
    def _reloading_write(self, postings: bool = False) -> Iterator[tuple[Connection, int]]:
        """A write transaction and its generation, after which readers reload everything
        (it moves the epoch: `load_snapshot`); with `postings`, a write that rewrites posting
        rows, after which copies of the inverted file reload too (`postings_epoch`)."""
        with self.engine.begin() as conn:
            generation = self._bump_generation(conn)
            # What `postings_epoch` answered before (an index from before it was kept: the
            # epoch), kept when this write rewrites no posting row.
            before = read_meta(conn, POSTINGS_EPOCH_KEY) or read_meta(conn, EPOCH_KEY) or "0"
            yield conn, generation
            _set_meta(conn, EPOCH_KEY, str(generation))
            _set_meta(conn, POSTINGS_EPOCH_KEY, str(generation) if postings else before)

    def store_hub_factors(self, factors: np.ndarray) -> None:
        """Keep `factors` `(n,) float32` by pk with the frozen weighting
        (`maintenance.store_hub_factors`), in a write that moves the epoch."""
        with self._reloading_write() as (conn, generation):
            if not maintenance.store_hub_factors(conn, factors, generation):
                raise IndexStoreError("no weighting is frozen yet: run prepare first")

    def compact(self) -> None:
        """Merge posting segments into one row per word, purge deleted images (their
        postings, keypoints, codes, thumbnails and records) and give the space back."""
        with self._reloading_write(postings=True) as (conn, _):
            maintenance.compact(conn)
        maintenance.return_free_space(self.engine)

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
