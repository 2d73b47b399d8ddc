"""`VisualIndex`: the one object that owns an index's lifecycle, as COLMAP's `VisualIndex`
does: open → (train) → add / delete → prepare → query.

It resolves what the index records once, when it is opened (the vocabulary, how images
are extracted and weighted), and every user goes through it: the CLI, the bulk build (it
is the build's `BuildTarget`), the HTTP service and the evaluation. So an image is always
described the way the index's images were, whoever sends it.

- **Weighting** is frozen by `prepare`: an idf vector, 0 for stop words, stored in the
  index. New images are normalised with it (inside their write transaction) and queries
  weighted with it, so scores are exact cosines until the next `prepare`, however many
  images were added or deleted meanwhile.
- **Consistency.** A query reads everything inside one read transaction, and scores with
  the in-memory `IndexSnapshot` of that same state; snapshots are immutable and replaced
  by one reference assignment, so the threads of a server never see a half-updated one.
  A request that starts after a write's response was received sees the write, in any
  process on the same database (replicas of the service on one PostgreSQL index, or
  workers on one SQLite file): every query first reads the index's write generation (one
  row) and, when it moved, loads only what changed since its snapshot (`load_snapshot`);
  records, pages and thumbnails are read from the database at each call, never cached.
- **Writers** hold the database's write lock (the generation row) only for their own
  transaction: images are decoded, described and quantised before it is taken.
- **Opening for search writes nothing** to the index.

Thread-safe: a server shares one instance between its request threads; writes are
serialised within the process by a lock, and across processes by the database.
"""

from __future__ import annotations

import hashlib
import logging
import os
import threading
import time
from collections import deque
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager, suppress
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from viewfinder.indexer.build import BuildOptions, BuildSummary, build_index
from viewfinder.indexer.decode import DecodeOptions, ImageDecodeError
from viewfinder.indexer.indexing import IndexSettings
from viewfinder.indexer.vocabulary import VOCABULARY_FORMAT_VERSION, VocabularyTree
from viewfinder.indexer.weighting import WeightingOptions, frozen_idf, image_norms
from viewfinder.service.search.hub_survey import survey_indexes
from viewfinder.service.search.hubness import HUBNESS, HubnessOptions
from viewfinder.service.search.index_front import IndexFront
from viewfinder.service.search.index_view import IndexView
from viewfinder.service.search.memory import available_memory
from viewfinder.service.search.query_options import SearchOptions
from viewfinder.service.search.snapshot import IndexSnapshot, idf_or_uniform, load_snapshot
from viewfinder.storage.catalogue import ImageRecord, NewImage
from viewfinder.storage.index_store import (
    IndexReader,
    IndexStore,
    IndexStoreError,
    NormsFunction,
    StoredWeighting,
)
from viewfinder.storage.resident_features import BYTES_PER_FEATURE, ResidentFeatures
from viewfinder.storage.resident_postings import ResidentPostings
from viewfinder.storage.vocabulary_store import VocabularyArtifact

logger = logging.getLogger("viewfinder.service")

#: The share of the memory still available that the inverted file may take when it is
#: first held in memory; past it, searches read the postings from the index instead.
RESIDENT_MEMORY_SHARE = 0.5
#: The bytes one feature's posting takes in memory, about (`ResidentPostings` holds 13 to
#: 20 per posting, see docs/scaling.md), for that estimate.
RESIDENT_BYTES_PER_FEATURE = 16.0


def _memory_budget() -> int | None:
    """Bytes that something first held in memory may take: `RESIDENT_MEMORY_SHARE` of the
    memory still available (`memory.available_memory`); None when that is unknown."""
    available = available_memory()
    return None if available is None else int(RESIDENT_MEMORY_SHARE * available)


@dataclass(frozen=True)
class AddOutcome:
    """What `VisualIndex.add` did."""

    image_id: str
    num_features: int
    replaced: bool  # an image of that id was replaced


@dataclass(frozen=True)
class PrepareSummary:
    """What `VisualIndex.prepare` did."""

    num_images: int  # live images the weighting was frozen over
    num_weighted_words: int  # words of non-zero idf (the others are stop words or unseen)
    bytes_before: int | None  # index size on disk (SQLite), before and after
    bytes_after: int | None
    seconds: float


def entry_norms(
    entries: Sequence[NewImage], num_words: int, weighting: WeightingOptions
) -> NormsFunction:
    """The norms of `entries` under the weighting the index has frozen (evaluated by
    `IndexStore.add_images` inside the write transaction)."""

    def norms(stored: StoredWeighting | None) -> list[tuple[float, float]]:
        word_idf = idf_or_uniform(stored, num_words)
        return [image_norms(e.words, word_idf, weighting) for e in entries]

    return norms


def freeze_weighting(
    store: IndexStore, num_words: int, weighting: WeightingOptions
) -> StoredWeighting:
    """Freeze the idf of the live images (`frozen_idf`) and renormalise them with it."""
    return store.freeze_weighting(
        num_words,
        lambda df, n: frozen_idf(df, n, weighting),
        lambda words, word_idf: image_norms(words, word_idf, weighting),
    )


class VisualIndex(IndexFront):
    """One index, opened on a location (a SQLite path or an SQLAlchemy URL)."""

    def __init__(
        self,
        store: IndexStore,
        limits: DecodeOptions = DecodeOptions(),
        verify_threads: int = 1,
        resident_postings: bool | None = None,
    ) -> None:
        """Prefer `open` and `create`. `limits` supplies the input limits (`max_pixels`,
        `min_side`) of whoever serves the index; everything else comes from the index.
        `verify_threads` verify a query's candidates in parallel, 1 (the default) on the
        query's own thread, 0 one per core: a candidate's verification is mostly short
        numpy and OpenCV calls between which the threads wait for each other's hold on the
        interpreter, and on 2 cores one thread per core made the median query slower and
        the slowest no faster (docs/benchmarks.md).
        `resident_postings` keeps the inverted file in memory (`ResidentPostings`, caught
        up with the index at every query) and ranks from it instead of reading postings
        from the database; None (the default) does so on PostgreSQL, where every read is
        a round trip to the server, and not on SQLite, whose reads are local. With it,
        the keypoints and descriptor codes that verification reads are held in memory too
        (`ResidentFeatures`, by pk). An inverted file too large for the memory available
        (`_postings_fit`) is never loaded: the index then reads the database; keypoints and
        codes take at most `RESIDENT_MEMORY_SHARE` of the memory left after it
        (`_features_for`), the others read from the database."""
        self.store = store
        if resident_postings is None:
            resident_postings = store.backend == "postgresql"
        self.resident_postings = resident_postings
        # The last few states of the inverted file in memory, oldest first.
        self._postings_history: deque[ResidentPostings] = deque(maxlen=4)
        self._postings_lock = threading.Lock()
        self._features: ResidentFeatures | None = None
        self._features_lock = threading.Lock()
        threads = verify_threads or os.cpu_count() or 1
        self._verifier = (
            ThreadPoolExecutor(threads, thread_name_prefix="verify") if threads > 1 else None
        )
        self._limits = limits
        self._tree: VocabularyTree | None = None
        self._settings = IndexSettings().with_limits(limits)
        self._snapshot: IndexSnapshot | None = None
        self._snapshot_lock = threading.Lock()
        self._write_lock = threading.Lock()
        self._vocabulary_digest: str | None = None
        artifact = store.load_vocabulary()
        if artifact is not None:
            self._tree = VocabularyTree.from_bytes(artifact.data)
            self._vocabulary_digest = hashlib.sha256(artifact.data).hexdigest()
            self._settings = IndexSettings.from_meta(
                {key: store.get_meta(key) for key in IndexSettings.KEYS}
            ).with_limits(limits)

    @classmethod
    def open(
        cls,
        location: str | Path,
        limits: DecodeOptions = DecodeOptions(),
        require_vocabulary: bool = True,
        upgrade: bool = False,
        verify_threads: int = 1,
        resident_postings: bool | None = None,
    ) -> VisualIndex:
        """Open an existing index (writing nothing to it, unless `upgrade` and its schema
        is older than this program's). Raises `IndexStoreError` when there is none, or when
        it has no vocabulary and `require_vocabulary`. `verify_threads` and
        `resident_postings` as in `__init__`."""
        store = IndexStore(location, create=False, upgrade=upgrade)
        try:
            index = cls(store, limits, verify_threads, resident_postings)
        except Exception:
            store.close()
            raise
        if require_vocabulary and index.tree is None:
            index.close()
            index.require_tree()  # raises, saying what to do
        return index

    @classmethod
    def create(
        cls,
        location: str | Path,
        limits: DecodeOptions = DecodeOptions(),
        verify_threads: int = 1,
        resident_postings: bool | None = None,
    ) -> VisualIndex:
        """Open the index at `location`, creating an empty one when there is none."""
        return cls(IndexStore(location, create=True), limits, verify_threads, resident_postings)

    def close(self) -> None:
        if self._verifier is not None:
            self._verifier.shutdown()
        self.store.close()

    def __enter__(self) -> VisualIndex:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- what the index records ----------------------------------------------------------
    @property
    def tree(self) -> VocabularyTree | None:
        return self._tree

    @property
    def verify_executor(self) -> ThreadPoolExecutor | None:
        """The threads that verify this index's candidates (None: the calling thread)."""
        return self._verifier

    @property
    def vocabulary_digest(self) -> str | None:
        """The SHA-256 of the stored vocabulary (None without one): two indexes share a
        vocabulary when their digests are equal."""
        return self._vocabulary_digest

    def require_tree(self) -> VocabularyTree:
        if self._tree is None:
            raise IndexStoreError(
                "the index has no vocabulary yet: build it first (viewfinder build)"
            )
        return self._tree

    @property
    def settings(self) -> IndexSettings:
        """How this index's images are extracted, thumbnailed and weighted."""
        return self._settings

    @property
    def weighting(self) -> WeightingOptions:
        return self._settings.weighting

    def set_vocabulary(self, tree: VocabularyTree, settings: IndexSettings) -> None:
        """Store the vocabulary and the settings every image will be indexed with."""
        data = tree.to_bytes()
        with self._write_lock:
            self.store.save_vocabulary(
                VocabularyArtifact(
                    data, VOCABULARY_FORMAT_VERSION, tree.num_words, asdict(tree.options)
                ),
                settings.to_meta(),
            )
            self._vocabulary_digest = hashlib.sha256(data).hexdigest()
            self._tree = tree
            self._settings = settings.with_limits(self._limits)
            self._snapshot = None
            self._postings_history.clear()
            self._features = None

    # -- writing -------------------------------------------------------------------------
    def add_entry(self, entry: NewImage) -> AddOutcome:
        """Write one prepared entry (see `prepare_entry`); committed on return. Whether it
        replaced an image is what its own write transaction did, so two processes adding
        one id at once are told apart (the later one replaced the earlier)."""
        with self._write_lock:
            pks = self._write([entry])
        return AddOutcome(entry.image_id, len(entry.words), bool(self.store.replacing(pks)))

    def add_entries(self, entries: Sequence[NewImage]) -> list[int]:
        """Write prepared entries in one transaction; returns their internal pks."""
        with self._write_lock:
            return self._write(entries)

    def _write(self, entries: Sequence[NewImage]) -> list[int]:
        return self.store.add_images(
            entries, entry_norms(entries, self.require_tree().num_words, self.weighting)
        )

    def update_metadata(self, image_id: str, metadata: dict[str, Any]) -> ImageRecord | None:
        """Replace the metadata of `image_id` (a `MetadataError` when it cannot be stored);
        its updated record, or None when it is not indexed."""
        with self._write_lock:
            return self.store.update_metadata(image_id, metadata)

    def delete(self, image_id: str) -> bool:
        """Remove `image_id` from every later result; False when it is not indexed."""
        with self._write_lock:
            return self.store.delete_image(image_id)

    def needs_prepare(self) -> bool:
        """Whether `prepare` would change anything: never prepared, images added or deleted
        since, or posting segments to merge."""
        stored = self.store.stored_weighting()
        if stored is None:
            return True
        return (
            any(self.store.count_changes_since(stored.generation)) or self.store.num_segments() > 1
        )

    def prepare(
        self,
        shared: tuple[np.ndarray, int] | None = None,
        *,
        hubness: HubnessOptions = HUBNESS,
        progress: bool = False,
    ) -> PrepareSummary:
        """Merge posting segments and purge deleted images, then freeze the weighting over
        the live images (idf, stop list) and renormalise every image with it, then measure
        the images' hubness (`hubness.sample` of them ranked as queries; `hub_survey`).
        `shared` is a larger collection's weighting instead, `(idf (num_words,) float32,
        num_images)`, frozen as it is (a shard of a sharded index: see
        `collection_counts`; the sharded index then surveys hubness over every shard).

        The weighting records the generation the prepare leaves (its hub factors, or else
        its freeze, are the last write): `stats()` reads `prepared_generation ==
        generation` until the next write."""
        start = time.perf_counter()
        num_words = self.require_tree().num_words
        weighting = self.weighting
        before = self.store.size_bytes()
        with self._write_lock:
            self.store.compact()
            if shared is None:
                stored = freeze_weighting(self.store, num_words, weighting)
            else:
                stored = self.store.freeze_weighting(
                    num_words, shared, lambda w, i: image_norms(w, i, weighting)
                )
            if shared is None:
                survey_indexes([self], lambda _: 0, hubness, progress)
        return PrepareSummary(
            stored.num_images,
            int(np.count_nonzero(stored.idf)),
            before,
            self.store.size_bytes(),
            time.perf_counter() - start,
        )

    def collection_counts(self) -> tuple[np.ndarray, int]:
        """The document frequency of every word `(num_words,) int64` over the live images,
        and their number: what a weighting is frozen from, summed over the shards of a
        sharded index."""
        num_words = self.require_tree().num_words
        with self.store.read() as reader:
            return reader.all_document_frequencies(num_words), reader.count_images()

    def build(
        self,
        files: Sequence[tuple[str, Path]],
        options: BuildOptions = BuildOptions(),
        progress: bool = True,
    ) -> BuildSummary:
        """The bulk job (`viewfinder.indexer.build.build_index`) on this index."""
        return build_index(self, files, options, progress)

    # -- reading -------------------------------------------------------------------------
    def _snapshot_for(self, reader: IndexReader) -> IndexSnapshot:
        """The scoring state matching what `reader` sees; published for later queries when
        it is the newest."""
        current = self._snapshot
        snapshot = load_snapshot(reader, self.require_tree().num_words, current)
        if snapshot is not current:
            with self._snapshot_lock:
                if self._snapshot is None or snapshot.generation > self._snapshot.generation:
                    self._snapshot = snapshot
        return snapshot

    def _postings_for(self, reader: IndexReader) -> ResidentPostings | None:
        """The inverted file in memory as `reader` sees it, published for later queries
        when it is the newest: caught up from the newest held (new segments only, or all
        again after a `prepare`). A reader older than the newest gets the copy of its own
        generation when one of the last few is held, else None (it reads the database)."""
        generation = reader.generation()
        with self._postings_lock:  # one load at a time
            held = {p.generation: p for p in self._postings_history}
            if generation in held:
                return held[generation]
            newest = self._postings_history[-1] if self._postings_history else None
            if newest is not None and generation < newest.generation:
                return None
            if newest is None and not self._postings_fit(reader):
                self.resident_postings = False  # from now on, every search reads the database
                return None
            postings = ResidentPostings.load(reader) if newest is None else newest.refreshed(reader)
            if newest is not None and postings.epoch != newest.epoch:
                self._postings_history.clear()  # reloaded whole: the old copies share nothing
                self._features = None  # a compaction purged images: their copies go too
            self._postings_history.append(postings)
        return postings

    def _postings_fit(self, reader: IndexReader) -> bool:
        """Whether the inverted file, at about `RESIDENT_BYTES_PER_FEATURE` bytes per
        feature, takes at most `RESIDENT_MEMORY_SHARE` of the memory still available
        (`memory.available_memory`; assumed to fit when that is unknown). Logged when not."""
        budget = _memory_budget()
        needed = RESIDENT_BYTES_PER_FEATURE * reader.count_features()
        if budget is None or needed <= budget:
            return True
        logger.warning(
            "the inverted file of %s would take about %.0f MB of the %.0f MB of memory "
            "available: its postings are read from the index at every search instead",
            self.store.display_url,
            needed / 1e6,
            budget / RESIDENT_MEMORY_SHARE / 1e6,
        )
        return False

    def _features_for(self, reader: IndexReader) -> ResidentFeatures:
        """The keypoints and codes held in memory, loaded at the first call: all of them
        when they take at most `RESIDENT_MEMORY_SHARE` of the memory still available (at
        about `BYTES_PER_FEATURE` a feature), else none at first; either way kept within
        that share, the images searched since added while they fit."""
        held = self._features
        if held is not None:
            return held
        with self._features_lock:  # one load at a time
            if self._features is not None:
                return self._features
            budget = _memory_budget()
            if budget is not None and BYTES_PER_FEATURE * reader.count_features() > budget:
                logger.warning(
                    "the keypoints and codes of %s would take more than the %.0f MB of "
                    "memory they may: only those of the images searched are kept",
                    self.store.display_url,
                    budget / 1e6,
                )
                self._features = ResidentFeatures(budget)
            else:
                self._features = ResidentFeatures.load(reader, budget or 0)
            return self._features

    def warm(self) -> None:
        """Load what queries keep in memory now (the snapshot, and the inverted file, the
        keypoints and the codes when they are resident), not at the first query; then
        search once by the first indexed image and once with its thumbnail as an upload,
        so that the first query does not pay either for the compiled kernels' first calls
        (loading them from numba's cache) and the libraries' set-up. A failure of those
        searches is logged, not raised: they only primed the path."""
        with self.view():
            pass
        try:
            records, _ = self.page(0, 1)
            if records and self._tree is not None:
                first = records[0].image_id
                self.search_indexed(first, SearchOptions(top_k=1))
                thumbnail = self.thumbnail(first)
                if thumbnail:
                    with suppress(ImageDecodeError):  # refused by the input limits: no upload
                        self.search(thumbnail, SearchOptions(top_k=1))
        except Exception as exc:  # noqa: BLE001 — priming must never fail a load that worked
            logger.warning("the warm-up search of %s failed", self.store.display_url, exc_info=exc)

    @contextmanager
    def view(self) -> Iterator[IndexView]:
        """One consistent state of the index for a `Query` to read: a read transaction and
        the in-memory snapshot of the state it sees (and its inverted file, keypoints and
        codes, when resident), with the tree and the weighting."""
        tree = self.require_tree()
        with self.store.read() as reader:
            postings = self._postings_for(reader) if self.resident_postings else None
            if self.resident_postings:
                reader.resident = self._features_for(reader)
            snapshot = self._snapshot_for(reader)
            yield IndexView(reader, snapshot, tree, self.weighting, postings)

    def live_image_ids(self) -> set[str]:
        return self.store.live_image_ids()

    def get(self, image_id: str) -> ImageRecord | None:
        return self.store.get_image(image_id)

    def page(self, offset: int, limit: int) -> tuple[list[ImageRecord], int]:
        """Records `offset … offset + limit` in the order they were added, and the total."""
        with self.store.read() as reader:
            return reader.list_images(offset, limit), reader.count_images()

    def thumbnail(self, image_id: str) -> bytes | None:
        return self.store.thumbnail(image_id)

    def stats(self) -> dict[str, Any]:
        """Counts, sizes and how far the index is from its last `prepare`."""
        with self.store.read() as reader:
            stored = reader.stored_weighting()
            added, deleted = reader.count_changes_since(stored.generation if stored else 0)
            return {
                "images": reader.count_images(),
                "features": reader.count_features(),
                "vocabulary_size": self._tree.num_words if self._tree else 0,
                "index_bytes": self.store.size_bytes(),
                "generation": reader.generation(),
                "prepared_generation": stored.generation if stored else None,
                "added_since_prepare": added,
                "deleted_since_prepare": deleted,
                "segments": reader.num_segments(),
            }

    def ping(self) -> None:
        """Raise when the index cannot be read."""
        self.store.generation()
