"""`IndexStore`: the one object the indexer and the service use to read and write an index.

It wraps an SQLAlchemy engine (any URL; a plain path means SQLite in WAL mode) and runs
every write batch in one transaction, so an interrupted job leaves the index as it was
after its last committed batch.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import Connection, Integer, Text, bindparam, cast, func, insert, select, update

from storage import inverted_file
from storage.catalogue import ImageRecord, NewImage
from storage.database import database_url, insert_many, open_engine
from storage.keypoint_store import pack_keypoints, unpack_keypoints
from storage.schema import descriptor_codes, images, keypoints, meta, thumbnails
from storage.vocabulary_store import VocabularyArtifact, load_vocabulary, save_vocabulary

#: Version of the table layout; an index written by another version is refused.
SCHEMA_VERSION = 1


class IndexStoreError(RuntimeError):
    """The index cannot be used (wrong schema version, missing vocabulary…)."""


class IndexStore:
    """Persistence of one index: catalogue, keypoints, vocabulary, inverted file."""

    def __init__(self, location: str | Path, create: bool = True) -> None:
        self.url = database_url(location)
        if not create and self.url.startswith("sqlite:///") and not Path(self.url[10:]).exists():
            raise IndexStoreError(f"no index at {location}")
        self.engine = open_engine(location, create=create)
        with self.engine.begin() as conn:
            version = self._get_meta(conn, "schema_version")
            if version is None:
                self._set_meta(conn, "schema_version", str(SCHEMA_VERSION))
            elif int(version) != SCHEMA_VERSION:
                raise IndexStoreError(f"index schema version {version} is not supported "
                                      f"(this program reads version {SCHEMA_VERSION})")

    def close(self) -> None:
        self.engine.dispose()

    # -- meta ----------------------------------------------------------------------
    @staticmethod
    def _get_meta(conn: Connection, key: str) -> str | None:
        return conn.execute(select(meta.c.value).where(meta.c.key == key)).scalar()

    @staticmethod
    def _set_meta(conn: Connection, key: str, value: str) -> None:
        if conn.execute(update(meta).where(meta.c.key == key).values(value=value)).rowcount == 0:
            conn.execute(insert(meta).values(key=key, value=value))

    def get_meta(self, key: str) -> str | None:
        with self.engine.connect() as conn:
            return self._get_meta(conn, key)

    def set_meta(self, key: str, value: str) -> None:
        with self.engine.begin() as conn:
            self._set_meta(conn, key, value)

    def _bump_generation(self, conn: Connection) -> int:
        # The first statement of every write transaction, and an UPDATE: it takes SQLite's
        # write lock before anything is read, so concurrent writers get distinct values.
        bumped = (update(meta).where(meta.c.key == "generation")
                  .values(value=cast(cast(meta.c.value, Integer) + 1, Text)))
        if conn.execute(bumped).rowcount == 0:
            conn.execute(insert(meta).values(key="generation", value="1"))
        return int(self._get_meta(conn, "generation") or 0)

    def generation(self) -> int:
        """A counter that changes with every committed write; readers poll it to refresh."""
        return int(self.get_meta("generation") or 0)

    # -- vocabulary ------------------------------------------------------------------
    def save_vocabulary(self, artifact: VocabularyArtifact) -> None:
        with self.engine.begin() as conn:
            if self._count(conn) > 0:
                raise IndexStoreError("the index already holds images quantised with another "
                                      "vocabulary; build a new index to change it")
            self._bump_generation(conn)
            save_vocabulary(conn, artifact)

    def load_vocabulary(self) -> VocabularyArtifact | None:
        with self.engine.connect() as conn:
            return load_vocabulary(conn)

    # -- writing ---------------------------------------------------------------------
    def add_images(self, batch: Sequence[NewImage], norms: Sequence[tuple[float, float]]) -> list[int]:
        """Add (or replace, by `image_id`) a batch of images in one transaction.

        `norms[i]` is `(l1, l2)` of image i's weighted word vector. Returns internal pks.
        """
        if not batch:
            return []
        last = {im.image_id: i for i, im in enumerate(batch)}  # a repeated id: the last wins
        if len(last) < len(batch):
            keep = sorted(last.values())
            batch, norms = [batch[i] for i in keep], [norms[i] for i in keep]
        now = datetime.now(timezone.utc)
        with self.engine.begin() as conn:
            segment = self._bump_generation(conn)
            self._delete_live(conn, [im.image_id for im in batch])
            pks: list[int] = []
            for im, (l1, l2) in zip(batch, norms):
                pk = conn.execute(insert(images).values(
                    image_id=im.image_id, source_path=im.source_path, width=int(im.width),
                    height=int(im.height), num_features=int(len(im.words)),
                    metadata=im.metadata or {}, added_at=now, deleted=False,
                    norm_l1=float(l1), norm_l2=float(l2))).inserted_primary_key[0]
                pks.append(int(pk))
            insert_many(conn, keypoints, [
                (pk, pack_keypoints(np.asarray(im.keypoints, np.float32), np.asarray(im.words, np.int32)))
                for pk, im in zip(pks, batch)])
            coded = []
            for pk, im in zip(pks, batch):
                if im.codes is None:
                    continue
                codes = np.ascontiguousarray(im.codes, np.int8)
                if codes.ndim != 2 or codes.shape[0] != len(im.words):
                    raise ValueError(f"codes {codes.shape} of {im.image_id!r} do not match its "
                                     f"{len(im.words)} keypoints")
                coded.append((pk, codes))
            if coded:
                insert_many(conn, descriptor_codes, [(pk, c.shape[1], c.tobytes()) for pk, c in coded])
            thumbs = [{"image_pk": pk, "jpeg": im.thumbnail_jpeg}
                      for pk, im in zip(pks, batch) if im.thumbnail_jpeg]
            if thumbs:
                conn.execute(insert(thumbnails), thumbs)
            all_words = np.concatenate([np.asarray(im.words, np.int64) for im in batch])
            all_pks = np.concatenate([np.full(len(im.words), pk, np.int64) for pk, im in zip(pks, batch)])
            if all_words.size:
                unique_words, offsets, post_pks, tfs = inverted_file.group_postings(all_pks, all_words)
                inverted_file.write_segment(conn, segment, unique_words, offsets, post_pks, tfs)
                inverted_file.add_document_frequencies(conn, unique_words, np.diff(offsets))
            return pks

    def delete_image(self, image_id: str) -> bool:
        """Remove an image from every future result; False when it is not indexed."""
        with self.engine.begin() as conn:
            self._bump_generation(conn)
            return self._delete_live(conn, [image_id]) > 0

    def _delete_live(self, conn: Connection, image_ids: Sequence[str]) -> int:
        rows = []
        for start in range(0, len(image_ids), 5000):
            rows += conn.execute(select(images.c.pk).where(
                images.c.image_id.in_(list(image_ids[start:start + 5000])),
                images.c.deleted.is_(False))).scalars().all()
        if not rows:
            return 0
        words = [np.unique(unpack_keypoints(data)[1]) for data in conn.execute(
            select(keypoints.c.data).where(keypoints.c.image_pk.in_(rows))).scalars()]
        if words:
            unique, counts = np.unique(np.concatenate(words), return_counts=True)
            inverted_file.add_document_frequencies(conn, unique, -counts)
        conn.execute(update(images).where(images.c.pk.in_(rows)).values(deleted=True))
        return len(rows)

    def set_norms(self, pks: np.ndarray, l1: np.ndarray, l2: np.ndarray) -> None:
        """Store recomputed norms (after document frequencies changed)."""
        with self.engine.begin() as conn:
            self._bump_generation(conn)
            stmt = (update(images).where(images.c.pk == bindparam("b_pk"))
                    .values(norm_l1=bindparam("b_l1"), norm_l2=bindparam("b_l2")))
            rows = [{"b_pk": int(p), "b_l1": float(a), "b_l2": float(b)} for p, a, b in zip(pks, l1, l2)]
            for start in range(0, len(rows), 50_000):
                conn.execute(stmt, rows[start:start + 50_000])
            self._set_meta(conn, "norms_generation", self._get_meta(conn, "generation") or "0")

    def compact(self) -> None:
        """Merge posting segments into one row per word and drop deleted images' postings."""
        with self.engine.begin() as conn:
            self._bump_generation(conn)
            live = np.array(conn.execute(select(images.c.pk).where(images.c.deleted.is_(False))
                                         .order_by(images.c.pk)).scalars().all(), np.int64)
            inverted_file.compact(conn, live)
        if self.engine.dialect.name == "sqlite":
            with self.engine.connect() as conn:
                conn.exec_driver_sql("PRAGMA wal_checkpoint(TRUNCATE)")

    # -- reading ---------------------------------------------------------------------
    @staticmethod
    def _count(conn: Connection) -> int:
        return int(conn.execute(select(func.count()).select_from(images)
                                .where(images.c.deleted.is_(False))).scalar_one())

    def count_images(self) -> int:
        with self.engine.connect() as conn:
            return self._count(conn)

    def count_features(self) -> int:
        with self.engine.connect() as conn:
            return int(conn.execute(select(func.coalesce(func.sum(images.c.num_features), 0))
                                    .where(images.c.deleted.is_(False))).scalar_one())

    def live_image_ids(self) -> set[str]:
        with self.engine.connect() as conn:
            return set(conn.execute(select(images.c.image_id)
                                    .where(images.c.deleted.is_(False))).scalars())

    def get_image(self, image_id: str) -> ImageRecord | None:
        with self.engine.connect() as conn:
            row = conn.execute(select(images).where(images.c.image_id == image_id,
                                                    images.c.deleted.is_(False))).first()
            return ImageRecord.from_row(row) if row else None

    def images_by_pk(self, pks: Sequence[int], live_only: bool = False) -> dict[int, ImageRecord]:
        """Records of `pks` (those still live only, when `live_only`)."""
        query = select(images).where(images.c.pk.in_([int(p) for p in pks]))
        if live_only:
            query = query.where(images.c.deleted.is_(False))
        with self.engine.connect() as conn:
            rows = conn.execute(query).all()
            return {r.pk: ImageRecord.from_row(r) for r in rows}

    def list_images(self, offset: int = 0, limit: int = 100) -> list[ImageRecord]:
        with self.engine.connect() as conn:
            rows = conn.execute(select(images).where(images.c.deleted.is_(False))
                                .order_by(images.c.pk).offset(offset).limit(limit)).all()
            return [ImageRecord.from_row(r) for r in rows]

    def thumbnail(self, image_id: str) -> bytes | None:
        with self.engine.connect() as conn:
            return conn.execute(select(thumbnails.c.jpeg).join(images, images.c.pk == thumbnails.c.image_pk)
                                .where(images.c.image_id == image_id, images.c.deleted.is_(False))).scalar()

    def keypoints(self, pks: Sequence[int]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """Geometry `(N, 4) float32` and words `(N,) int32` of each image in `pks`."""
        with self.engine.connect() as conn:
            rows = conn.execute(select(keypoints.c.image_pk, keypoints.c.data)
                                .where(keypoints.c.image_pk.in_([int(p) for p in pks]))).all()
            return {pk: unpack_keypoints(data) for pk, data in rows}

    def descriptor_codes(self, pks: Sequence[int]) -> dict[int, np.ndarray]:
        """Descriptor codes `(N, dims) int8` of each image in `pks` that has them."""
        with self.engine.connect() as conn:
            rows = conn.execute(select(descriptor_codes.c.image_pk, descriptor_codes.c.dims,
                                       descriptor_codes.c.data)
                                .where(descriptor_codes.c.image_pk.in_([int(p) for p in pks]))).all()
        return {pk: np.frombuffer(data, np.int8).reshape(-1, dims) for pk, dims, data in rows}

    def iter_image_words(self, batch_size: int = 2000) -> Iterator[tuple[int, np.ndarray]]:
        """`(pk, words (N,) int32)` of every live image, in pk order."""
        last = 0
        while True:
            with self.engine.connect() as conn:
                rows = conn.execute(select(keypoints.c.image_pk, keypoints.c.data)
                                    .join(images, images.c.pk == keypoints.c.image_pk)
                                    .where(keypoints.c.image_pk > last, images.c.deleted.is_(False))
                                    .order_by(keypoints.c.image_pk).limit(batch_size)).all()
            if not rows:
                return
            for pk, data in rows:
                yield pk, unpack_keypoints(data)[1]
            last = rows[-1][0]

    def image_norms(self, after_pk: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """`(pks, norm_l1, norm_l2, deleted)` arrays of images with pk > `after_pk`."""
        with self.engine.connect() as conn:
            rows = conn.execute(select(images.c.pk, images.c.norm_l1, images.c.norm_l2, images.c.deleted)
                                .where(images.c.pk > after_pk).order_by(images.c.pk)).all()
        if not rows:
            return (np.zeros(0, np.int64), np.zeros(0), np.zeros(0), np.zeros(0, bool))
        arr = np.array([(r[0], r[1], r[2], float(r[3])) for r in rows], np.float64)
        return arr[:, 0].astype(np.int64), arr[:, 1], arr[:, 2], arr[:, 3].astype(bool)

    def deleted_pks(self) -> np.ndarray:
        with self.engine.connect() as conn:
            return np.array(conn.execute(select(images.c.pk).where(images.c.deleted.is_(True))).scalars().all(),
                            np.int64)

    def document_frequencies(self, words: np.ndarray) -> np.ndarray:
        with self.engine.connect() as conn:
            return inverted_file.document_frequencies(conn, words)

    def all_document_frequencies(self, num_words: int) -> np.ndarray:
        with self.engine.connect() as conn:
            return inverted_file.all_document_frequencies(conn, num_words)

    def read_postings(self, words: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """See `inverted_file.read_postings`."""
        with self.engine.connect() as conn:
            return inverted_file.read_postings(conn, words)

    def num_segments(self) -> int:
        with self.engine.connect() as conn:
            return inverted_file.num_segments(conn)

    def size_bytes(self) -> int | None:
        """Bytes on disk (SQLite file plus its WAL); None for server databases."""
        if not self.url.startswith("sqlite:///"):
            return None
        path = self.url[len("sqlite:///"):]
        return sum(os.path.getsize(p) for p in (path, path + "-wal") if os.path.exists(p))

    def describe(self) -> dict[str, Any]:
        return {"url": self.url, "images": self.count_images(), "features": self.count_features(),
                "segments": self.num_segments(), "bytes": self.size_bytes()}
