"""`ShardedIndex`: N ordinary indexes that share one vocabulary, owned as one index.

Every image lives on exactly one shard, `storage.shard_layout.shard_of(image_id, N)`, and
every write goes to that shard alone (a replace keeps its id, hence its shard, and stays
one transaction). `prepare` is collection-wide: the document frequencies of every shard are
summed and one weighting, frozen over all of them, is stored in each, so that a score is
the number one index holding every image would give (`sharded_view` states why the merge
of the shards' answers is then exact). It has the methods of `VisualIndex` that the CLI,
the bulk build and the HTTP service use, so each of them takes either.

The shards are opened in this process, a query's stages running on them in parallel
threads, or, with a `cluster`, served by Dask actors (`shard_cluster`), each holding its
shard's index in a worker's memory; a query is then fanned out to them and merged here.
A shard that does not answer within the deadline is left out of a search, whose result
names it (`SearchResult.missing_shards`), or fails it (`ShardUnavailable`) when partial
results are not wanted.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from viewfinder.indexer.build import BuildOptions, BuildSummary, build_index
from viewfinder.indexer.decode import DecodeOptions
from viewfinder.indexer.indexing import IndexSettings
from viewfinder.indexer.vocabulary import VocabularyTree
from viewfinder.indexer.weighting import WeightingOptions, frozen_idf
from viewfinder.service.search.hub_survey import survey_indexes
from viewfinder.service.search.hubness import HUBNESS, HubnessOptions
from viewfinder.service.search.index_front import IndexFront
from viewfinder.service.search.query import SearchResult
from viewfinder.service.search.sharded_view import ShardedView, ShardUnavailable, shard_key
from viewfinder.service.search.visual_index import (
    AddOutcome,
    PrepareSummary,
    VisualIndex,
)
from viewfinder.storage.catalogue import ImageRecord, NewImage
from viewfinder.storage.database import ensure_database
from viewfinder.storage.index_store import IndexStoreError
from viewfinder.storage.shard_layout import ShardLayout, read_layout

T = TypeVar("T")


@dataclass(frozen=True)
class ShardServing:
    """How a sharded index's shards are served: by the actors of the Dask `cluster`
    (`local:N` or a scheduler address; empty: opened in this process), each call given
    `deadline` seconds, a search some shard did not answer returning the others' hits
    when `partial_results`."""

    cluster: str = ""
    deadline: float | None = None
    partial_results: bool = True


class ShardedStore:
    """What the CLI reads of a sharded index's storage: its meta (kept on the first shard:
    the record of build failures) and its description, summed over the shards."""

    def __init__(self, layout: ShardLayout, shards: Sequence[VisualIndex]) -> None:
        self.layout = layout
        self.shards = shards

    def get_meta(self, key: str) -> str | None:
        return self.shards[0].store.get_meta(key)

    def set_meta(self, key: str, value: str) -> None:
        self.shards[0].store.set_meta(key, value)

    @property
    def backend(self) -> str:
        """The shards' database dialect (`sqlite`, `postgresql`), or `mixed`."""
        names = {s.store.backend for s in self.shards}
        return names.pop() if len(names) == 1 else "mixed"

    def count_images(self) -> int:
        return sum(s.store.count_images() for s in self.shards)

    def live_image_ids(self) -> set[str]:
        return set().union(*(s.store.live_image_ids() for s in self.shards))

    def size_bytes(self) -> int | None:
        sizes = [s.store.size_bytes() for s in self.shards]
        return None if any(b is None for b in sizes) else sum(b for b in sizes if b is not None)

    def describe(self) -> dict[str, Any]:
        parts = [s.store.describe() for s in self.shards]
        return {
            "url": f"{self.layout.path} ({len(parts)} shards)",
            "shards": len(parts),
            "images": sum(p["images"] for p in parts),
            "features": sum(p["features"] for p in parts),
            "segments": sum(p["segments"] for p in parts),
            "bytes": self.size_bytes(),
        }


def _opened_view(shard: Any, stack: ExitStack) -> Any:
    """`shard`'s view, entered on `stack`; None when the shard does not answer."""
    try:
        return stack.enter_context(shard.view())
    except ShardUnavailable:
        return None


class _Unavailable:
    """Stands for the view of a shard that did not open one (it is `missing`)."""

    def __getattr__(self, name: str) -> Any:
        raise AttributeError(f"a missing shard has no {name}")


class ShardedIndex(IndexFront):
    """The shards of a layout file, opened as one index."""

    def __init__(
        self,
        layout: ShardLayout,
        shards: Sequence[Any],
        cluster: Any = None,
        partial_results: bool = True,
    ) -> None:
        """Prefer `open` and `create`. `shards` are `VisualIndex`es or `RemoteShard`s;
        `cluster`, when given, is closed with the index."""
        self.layout = layout
        self.shards = list(shards)
        self.store = ShardedStore(layout, self.shards)
        self.partial_results = partial_results
        self._cluster = cluster
        self._fan_out = ThreadPoolExecutor(len(self.shards), thread_name_prefix="shard")
        self._verifier = self.shards[0].verify_executor  # one pool verifies for every shard
        self._write_lock = threading.Lock()
        try:
            self._check_vocabularies()
        except BaseException:
            self.close()
            raise

    @classmethod
    def open(
        cls,
        location: str | Path,
        limits: DecodeOptions = DecodeOptions(),
        require_vocabulary: bool = True,
        upgrade: bool = False,
        serving: ShardServing = ShardServing(),
    ) -> ShardedIndex:
        """Open the sharded index described by the layout file `location`; every shard
        must exist (`IndexStoreError` names the first that does not). With
        `serving.cluster` (`local:N` or a scheduler address) the shards are served by Dask
        actors (see `ShardServing`)."""
        layout = read_layout(location)
        if serving.cluster:
            served = cls._served(layout, limits, serving, create=False)
            if require_vocabulary and served.tree is None:
                served.close()
                served.require_tree()  # raises, saying what to do
            return served
        with ExitStack() as stack:
            shards = []
            for i, shard in enumerate(layout.shards):
                try:
                    threads = 1 if i else 0  # the first shard's pool verifies for all
                    index = VisualIndex.open(
                        shard.location, limits, require_vocabulary, upgrade, threads
                    )
                except IndexStoreError as exc:
                    raise IndexStoreError(f"shard {shard.name}: {exc}") from None
                stack.callback(index.close)
                shards.append(index)
            stack.pop_all()
        return cls(layout, shards, partial_results=serving.partial_results)

    @classmethod
    def create(
        cls,
        location: str | Path,
        limits: DecodeOptions = DecodeOptions(),
        serving: ShardServing = ShardServing(),
    ) -> ShardedIndex:
        """Open the sharded index of the layout file `location`, creating the shards that
        do not exist yet (empty: SQLite files, or databases on their PostgreSQL servers);
        on Dask actors with `serving.cluster`."""
        layout = read_layout(location)
        for shard in layout.shards:
            if "://" not in shard.location:
                Path(shard.location).parent.mkdir(parents=True, exist_ok=True)
            else:
                ensure_database(shard.location)  # a PostgreSQL shard's database
        if serving.cluster:
            return cls._served(layout, limits, serving, create=True)
        shards = []
        try:
            for i, shard in enumerate(layout.shards):
                shards.append(
                    VisualIndex.create(shard.location, limits, verify_threads=1 if i else 0)
                )
        except BaseException:
            for index in shards:
                index.close()
            raise
        return cls(layout, shards)

    @classmethod
    def _served(
        cls, layout: ShardLayout, limits: DecodeOptions, serving: ShardServing, create: bool
    ) -> ShardedIndex:
        from viewfinder.service.search.shard_cluster import DEFAULT_DEADLINE, ShardCluster

        served = ShardCluster(serving.cluster)
        try:
            deadline = serving.deadline or DEFAULT_DEADLINE
            shards = served.shards(layout.shards, limits, deadline, create)
        except BaseException:
            served.close()
            raise
        return cls(layout, shards, served, serving.partial_results)

    def close(self) -> None:
        self._fan_out.shutdown()
        for index in self.shards:
            index.close()
        if self._cluster is not None:
            self._cluster.close()

    def __enter__(self) -> ShardedIndex:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _check_vocabularies(self) -> None:
        """Every shard holds the same vocabulary, or none (a layout being built)."""
        digests = {s.vocabulary_digest for s in self.shards} - {None}
        if len(digests) > 1:
            raise IndexStoreError(
                f"the shards of {self.layout.path} hold different vocabularies: "
                "a sharded index needs one vocabulary, trained once"
            )

    # -- what the index records ----------------------------------------------------------
    @property
    def tree(self) -> VocabularyTree | None:
        trees = [s.tree for s in self.shards]
        return None if any(t is None for t in trees) else trees[0]

    def require_tree(self) -> VocabularyTree:
        tree = self.tree
        if tree is None:
            raise IndexStoreError(
                "the sharded index has no vocabulary yet: build it first (viewfinder build)"
            )
        return tree

    @property
    def settings(self) -> IndexSettings:
        return self.shards[0].settings

    @property
    def weighting(self) -> WeightingOptions:
        return self.settings.weighting

    def set_vocabulary(self, tree: VocabularyTree, settings: IndexSettings) -> None:
        """Store the one vocabulary and the settings in every shard."""
        for index in self.shards:
            index.set_vocabulary(tree, settings)

    # -- writing -------------------------------------------------------------------------
    def shard_for(self, image_id: str) -> VisualIndex:
        """The shard that holds, or will hold, `image_id`."""
        return self.shards[self.layout.shard_of(image_id)]

    def add_entry(self, entry: NewImage) -> AddOutcome:
        return self.shard_for(entry.image_id).add_entry(entry)

    def add_entries(self, entries: Sequence[NewImage]) -> list[int]:
        """Write prepared entries, each shard's in one transaction of that shard; returns
        their keys."""
        by_shard: dict[int, list[NewImage]] = {}
        for entry in entries:
            by_shard.setdefault(self.layout.shard_of(entry.image_id), []).append(entry)
        keys: list[int] = []
        for shard, part in sorted(by_shard.items()):
            pks = self.shards[shard].add_entries(part)
            keys += [int(shard_key(pk, shard, len(self.shards))) for pk in pks]
        return keys

    def update_metadata(self, image_id: str, metadata: dict[str, Any]) -> ImageRecord | None:
        return self._keyed(self.shard_for(image_id).update_metadata(image_id, metadata))

    def delete(self, image_id: str) -> bool:
        return self.shard_for(image_id).delete(image_id)

    def needs_prepare(self) -> bool:
        """Whether `prepare` would change anything on some shard, or the shards' frozen
        weightings differ."""
        stored = [s.store.stored_weighting() for s in self.shards]
        if any(w is None for w in stored):
            return True
        first = stored[0]
        if any(
            w.num_images != first.num_images or not np.array_equal(w.idf, first.idf)
            for w in stored[1:]
        ):
            return True
        return any(s.needs_prepare() for s in self.shards)

    def prepare(
        self, *, hubness: HubnessOptions = HUBNESS, progress: bool = False
    ) -> PrepareSummary:
        """Freeze one weighting over every shard's live images (the document frequencies
        summed), store it in each shard and renormalise its images with it; then merge each
        shard's posting segments, purge its deleted images and measure the hubness of its
        images against a sample of the whole collection (`hub_survey`), as one index
        holding every shard's images would. Shards served by a cluster are prepared
        without the survey: prepare a sharded index from the shards themselves."""
        start = time.perf_counter()
        num_words = self.require_tree().num_words
        weighting = self.weighting
        before = self.store.size_bytes()
        with self._write_lock:
            df = np.zeros(num_words, np.int64)
            num_images = 0
            for counts, images in self._each(lambda shard: shard.collection_counts()):
                df += counts
                num_images += images
            idf = frozen_idf(df, num_images, weighting)
            self._each(lambda shard: shard.prepare((idf, num_images)))
            if all(isinstance(s, VisualIndex) for s in self.shards):
                survey_indexes(self.shards, self.layout.shard_of, hubness, progress)
        return PrepareSummary(
            num_images,
            int(np.count_nonzero(idf)),
            before,
            self.store.size_bytes(),
            time.perf_counter() - start,
        )

    def _each(self, fn: Callable[[Any], T]) -> list[T]:
        """`fn(shard)` on every shard, in parallel; in shard order."""
        return list(self._fan_out.map(fn, self.shards))

    def build(
        self,
        files: Sequence[tuple[str, Path]],
        options: BuildOptions = BuildOptions(),
        progress: bool = True,
    ) -> BuildSummary:
        """The bulk job on the sharded index: one vocabulary, each image to its shard."""
        return build_index(self, files, options, progress)

    # -- reading -------------------------------------------------------------------------
    @contextmanager
    def view(self) -> Iterator[ShardedView]:
        """One consistent state of every shard (each in its own read transaction); a shard
        that cannot open one is missing from the view."""
        with ExitStack() as stack:
            opened = self._each(lambda shard: _opened_view(shard, stack))
            views = [view if view is not None else _Unavailable() for view in opened]
            tree = self.require_tree()
            view = ShardedView(views, tree, self.weighting, self._fan_out, self.layout.shard_of)
            view.missing.update(i for i, v in enumerate(opened) if v is None)
            yield view

    def _answered(self, view: ShardedView, result: SearchResult) -> SearchResult:  # type: ignore[override]
        """`result`, naming the shards that did not answer; `ShardUnavailable` for the
        first of them when partial results are not wanted."""
        if not view.missing:
            return result
        missing = sorted(view.missing)
        if not self.partial_results:
            shard = self.layout.shards[missing[0]]
            raise ShardUnavailable(missing[0], shard.name, "it did not answer the search")
        return replace(result, missing_shards=tuple(self.layout.shards[s].name for s in missing))

    def live_image_ids(self) -> set[str]:
        return set().union(*(s.live_image_ids() for s in self.shards))

    def _keyed(self, record: ImageRecord | None, shard: int | None = None) -> ImageRecord | None:
        if record is None:
            return None
        if shard is None:
            shard = self.layout.shard_of(record.image_id)
        return replace(record, pk=int(shard_key(record.pk, shard, len(self.shards))))

    def get(self, image_id: str) -> ImageRecord | None:
        return self._keyed(self.shard_for(image_id).get(image_id))

    def page(self, offset: int, limit: int) -> tuple[list[ImageRecord], int]:
        """Records `offset … offset + limit` by shard, then in the order each shard's
        images were added, and the total: a page reads at most `limit` records of the
        shards it spans, whatever the offset."""
        totals = self._each(lambda shard: shard.store.count_images())
        records: list[ImageRecord] = []
        start = offset
        for shard, (index, total) in enumerate(zip(self.shards, totals, strict=True)):
            if len(records) >= limit:
                break
            if start >= total:
                start -= total
                continue
            part, _ = index.page(start, limit - len(records))
            records += [r for r in (self._keyed(r, shard) for r in part) if r is not None]
            start = 0
        return records, sum(totals)

    def thumbnail(self, image_id: str) -> bytes | None:
        return self.shard_for(image_id).thumbnail(image_id)

    def stats(self) -> dict[str, Any]:
        """The shards' counts summed (their generations listed per shard)."""
        parts = [s.stats() for s in self.shards]
        summed = ("images", "features", "added_since_prepare", "deleted_since_prepare", "segments")
        out: dict[str, Any] = {key: sum(p[key] for p in parts) for key in summed}
        out["vocabulary_size"] = parts[0]["vocabulary_size"]
        out["index_bytes"] = self.store.size_bytes()
        out["generation"] = max(p["generation"] for p in parts)
        prepared = [p["prepared_generation"] for p in parts]
        out["prepared_generation"] = None if None in prepared else min(prepared)
        out["shards"] = [
            {"name": shard.name, **p} for shard, p in zip(self.layout.shards, parts, strict=True)
        ]
        return out

    def ping(self) -> None:
        """Raise when some shard cannot be read (`ShardUnavailable` for a remote one)."""
        self._each(lambda shard: shard.ping())

    def shard_health(self) -> dict[str, bool]:
        """Whether each shard, by name, answers a read now."""

        def up(shard: Any) -> bool:
            try:
                shard.ping()
            except Exception:  # noqa: BLE001 — any failure to answer means down
                return False
            return True

        names = [s.name for s in self.layout.shards]
        return dict(zip(names, self._each(up), strict=True))
