"""The bulk job: index every image under a folder, in parallel, resumably.

Image ids are paths relative to the folder (with `/` separators). Each batch is committed
in one transaction, so a killed job loses at most the batch in flight, and a re-run skips
every image already indexed. Undecodable files are reported, never fatal.

The job writes through a `BuildTarget`, the index object that owns the index's lifecycle
(`viewfinder.service.search.visual_index.VisualIndex` implements it): the job extracts and
quantises, the index records settings, writes batches and prepares.

The extraction runs on a `WorkerPool`: this machine's worker processes (`_Workers`), or,
with `BuildOptions.cluster`, a Dask distributed cluster (`viewfinder.indexer.cluster`,
imported only then), which runs the same tasks.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from viewfinder.indexer.decode import ImageDecodeError
from viewfinder.indexer.descriptor_code import DescriptorCodeOptions, train_descriptor_code
from viewfinder.indexer.features import Features, extract_features
from viewfinder.indexer.hamming import HammingOptions
from viewfinder.indexer.image_files import find_images, load_features, read_file, save_features
from viewfinder.indexer.indexing import (
    IndexingOptions,
    IndexSettings,
    entry_from_features,
    prepare_entry,
)
from viewfinder.indexer.progress import progress_bar
from viewfinder.indexer.thread_limits import one_thread
from viewfinder.indexer.thumbnail import make_thumbnail
from viewfinder.indexer.vocabulary import VocabularyOptions, VocabularyTree
from viewfinder.indexer.vocabulary_kmeans import TaskMap, import_kmeans
from viewfinder.indexer.vocabulary_training import sample_descriptors, train_vocabulary
from viewfinder.indexer.weighting import WeightingOptions
from viewfinder.storage.catalogue import NewImage, image_id_problem, is_storable_image_id


@dataclass(frozen=True)
class BuildOptions:
    """Settings of `build_index` and `train_index`."""

    batch_size: int = 200  # images per committed transaction
    workers: int = 0  # extraction processes; 0 = one per CPU core
    # Dask cluster the extraction runs on instead: a scheduler address (tcp://host:8786) or
    # local:N (a LocalCluster of N one-thread worker processes); "" = this machine's `workers`.
    cluster: str = ""
    train_images: int = 5000  # images sampled (seeded) to train the vocabulary
    vocabulary: VocabularyOptions = VocabularyOptions()  # tree shape and k-means
    indexing: IndexingOptions = IndexingOptions()  # decoding, SIFT, thumbnails
    weighting: WeightingOptions = WeightingOptions()  # tf-idf (fixed when the index is created)
    # Per-feature descriptor codes for verification (trained with the vocabulary); None = none.
    descriptor_code: DescriptorCodeOptions | None = DescriptorCodeOptions()
    # Hamming-embedding signatures in the inverted file; None keeps plain tf-idf postings.
    hamming: HammingOptions | None = HammingOptions()


class BuildTarget(Protocol):
    """The index a build writes to."""

    @property
    def tree(self) -> VocabularyTree | None:
        """The vocabulary, None until one is stored."""

    @property
    def settings(self) -> IndexSettings:
        """The settings the index records (meaningful once it has a vocabulary)."""

    def set_vocabulary(self, tree: VocabularyTree, settings: IndexSettings) -> None:
        """Store the vocabulary and the settings images will be indexed with."""

    def live_image_ids(self) -> set[str]: ...

    def add_entries(self, entries: Sequence[NewImage]) -> list[int]:
        """Write entries in one transaction; returns their internal ids."""

    def needs_prepare(self) -> bool:
        """Whether `prepare` would change anything."""

    def prepare(self) -> object:
        """Freeze the weighting, merge postings, purge deleted images."""


@dataclass
class BuildSummary:
    """What a run did; `failed` lists `(image_id, reason)`."""

    indexed: int = 0
    skipped: int = 0
    failed: list[tuple[str, str]] = field(default_factory=list)
    trained: bool = False
    seconds: float = 0.0


# -- worker processes -------------------------------------------------------------------
# A build starts its worker processes once, for the training pass and the indexing pass.
# Each task names the options of its pass and, for indexing, the folder the tree was saved
# to (`VocabularyTree.save`): a worker maps the tree's arrays from there on its first task,
# so that the tree is neither serialised into the pool's pipes nor copied once per worker.
_worker_trees: dict[str, VocabularyTree] = {}


@dataclass(frozen=True)
class _Pass:
    """What every task of a pass shares: its settings, and where its tree is."""

    options: IndexingOptions
    tree: str = ""  # a `VocabularyTree.save` folder, or a key of `_worker_trees`
    grey_side: int = 0  # features keep their grey image shrunk to this side (0: none)


def _init_worker() -> None:
    global _worker_limits
    cv2.setNumThreads(1)  # one process per core already
    _worker_limits = one_thread("blas")  # held for the worker's life (see `indexer.thread_limits`)


_worker_limits: Any = None


def _install_tree(key: str, tree: VocabularyTree | None) -> None:
    """Make `tree` the one tasks name `key` by, in a worker process (None forgets it): how a
    remote cluster's workers receive the tree (`ClusterWorkers.share`)."""
    if tree is None:
        _worker_trees.pop(key, None)
    else:
        _worker_trees[key] = tree


def _tree_of(job: _Pass) -> VocabularyTree:
    tree = _worker_trees.get(job.tree)
    if tree is None:
        _worker_trees.clear()  # one tree at a time
        tree = _worker_trees[job.tree] = VocabularyTree.load(Path(job.tree))
    return tree


def _failure(image_id: str, exc: Exception) -> tuple[str, str]:
    if isinstance(exc, (ImageDecodeError, OSError)):
        return image_id, str(exc)
    return image_id, f"{type(exc).__name__}: {exc}"


def _index_one(item: tuple[str, str, str, _Pass]) -> NewImage | tuple[str, str]:
    """One image's entry; from its features cached by the training pass when there are."""
    image_id, path, cached, job = item
    try:
        tree, options = _tree_of(job), job.options
        data = read_file(Path(path))
        if not cached:
            return prepare_entry(image_id, data, tree, options, source_path=path)
        features, _ = load_features(Path(cached))
        thumbnail = make_thumbnail(data, options.thumbnail_side) if options.thumbnails else None
        return entry_from_features(image_id, features, tree, path, thumbnail_jpeg=thumbnail)
    except Exception as exc:  # noqa: BLE001 — one bad file must not stop the job
        return _failure(image_id, exc)


def _training_sample_one(
    item: tuple[str, str, str, int, int, _Pass],
) -> np.ndarray | tuple[str, str]:
    """Extract one training image, keep its features in `cache` (when given) for the
    indexing pass, and return a seeded sample of at most `quota` of its descriptors."""
    image_id, path, cache, seed, quota, job = item
    try:
        features = extract_features(read_file(Path(path)), job.options.features)
    except Exception as exc:  # noqa: BLE001
        return _failure(image_id, exc)
    if cache:
        save_features(Path(cache), features)
    descriptors = features.descriptors
    if descriptors.shape[0] > quota:
        chosen = np.random.default_rng(seed).choice(descriptors.shape[0], quota, replace=False)
        descriptors = descriptors[np.sort(chosen)]
    return descriptors


def _features_one(item: tuple[str, _Pass]) -> tuple[Features | str, float]:
    path, job = item
    start = time.perf_counter()
    try:
        features: Features | str = extract_features(
            read_file(Path(path)), job.options.features, job.grey_side
        )
    except Exception as exc:  # noqa: BLE001
        features = f"{type(exc).__name__}: {exc}"
    return features, time.perf_counter() - start


def extract_many(
    paths: Sequence[Path],
    options: IndexingOptions = IndexingOptions(),
    workers: int = 0,
    progress: bool = True,
    desc: str = "features",
    grey_side: int = 0,
) -> Iterator[tuple[Features | str, float]]:
    """Features of each file, in order, extracted in parallel: `(features or error message,
    seconds spent decoding and extracting)`; with `grey_side`, each keeps its grey image
    shrunk to that side (`Features.grey`)."""
    job = _Pass(options, grey_side=grey_side)
    items = [(str(p), job) for p in paths]
    with _Workers(workers) as pool:
        with progress_bar(total=len(items), desc=desc, unit="img", enabled=progress) as bar:
            for result in pool.map(_features_one, items):
                bar.update(
                    1
                )  # before handing it on: a caller that stops at the last one sees 100 %
                yield result


class WorkerPool(Protocol):
    """Where a build's tasks run: `_Workers` (this machine's processes) or
    `viewfinder.indexer.cluster.ClusterWorkers` (a Dask cluster)."""

    #: Whether the tasks see this process's files (the tree's folder, the feature cache).
    shares_files: bool

    def __enter__(self) -> WorkerPool: ...

    def __exit__(self, *exc: object) -> None: ...

    def share(self, tree: VocabularyTree, folder: Path) -> str:
        """Make `tree` available to the tasks; what a `_Pass` names it by."""

    def map(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[Any]:
        """`fn(item)` of each item (`fn` a module-level function), in the order of the items."""

    def processes(self) -> TaskMap | None:
        """`map` for the vocabulary trainer, or None to fit every node in this process."""


def worker_pool(options: BuildOptions) -> WorkerPool:
    """The pool a build with `options` runs its tasks on (started on first use)."""
    if not options.cluster:
        return _Workers(options.workers)
    from viewfinder.indexer.cluster import ClusterWorkers  # imports Dask: only for a cluster

    return ClusterWorkers(options.cluster, _init_worker, _install_tree)


class _Workers:
    """The processes a build extracts with, started on first use and kept for all its
    passes (spawned: a process holding database connections must not fork), or this
    process alone when `workers == 1`.

    `map` yields results in the order of its items. `share(tree, folder)` makes a tree
    available to the tasks and returns what a `_Pass` names it by: in this process the
    tree itself; for the pool a copy saved (uncompressed) under `folder`, which every
    worker maps instead of receiving it through a pipe.
    """

    shares_files = True

    def __init__(self, workers: int):
        self.workers = workers or os.cpu_count() or 1
        self._stack = ExitStack()
        self._pool: Any = None
        self._started = False

    def __enter__(self) -> _Workers:
        return self

    def __exit__(self, *exc: object) -> None:
        self._stack.close()

    def _start(self) -> None:
        if self._started:
            return
        self._started = True
        if self.workers == 1:
            self._stack.callback(cv2.setNumThreads, cv2.getNumThreads())
            cv2.setNumThreads(1)
            self._stack.enter_context(one_thread("blas"))
            self._stack.callback(_worker_trees.clear)
        else:
            ctx = mp.get_context("spawn")
            self._pool = self._stack.enter_context(ctx.Pool(self.workers, initializer=_init_worker))

    def share(self, tree: VocabularyTree, folder: Path) -> str:
        self._start()  # the workers start up while the tree is written
        if self._pool is None:
            key = f"in-process:{id(tree)}"
            _worker_trees.clear()
            _worker_trees[key] = tree
            return key
        tree.save(folder)
        return str(folder)

    def map(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[Any]:
        self._start()
        if self._pool is None:
            return map(fn, items)
        return self._pool.imap(fn, items, chunksize=1)

    def processes(self) -> TaskMap | None:
        """`map` when tasks run in the pool's processes; None when they run in this one."""
        self._start()
        return self.map if self._pool is not None else None


# -- jobs ------------------------------------------------------------------------------
def train_index(
    target: BuildTarget,
    files: Sequence[tuple[str, Path]],
    options: BuildOptions = BuildOptions(),
    progress: bool = True,
    cache: Path | None = None,
) -> VocabularyTree:
    """Train the vocabulary on a seeded sample of `files` and store it in the index, with
    the settings (`options.indexing`, `options.weighting`) its images will be indexed with.

    Memory is bounded by `max_training_descriptors`: each worker returns a seeded sample
    of at most `max_training_descriptors / len(sample)` descriptors of its image, never
    all of them. With `cache`, every sampled image's features are also written there
    (`<cache>/<position>.npz`, in sample order), so that indexing need not extract them
    again (the workers write them: not on a remote cluster, whose workers do not share this
    machine's files).
    """
    with worker_pool(options) as pool:
        return _train_index(target, files, options, progress, cache, pool)


def _train_index(
    target: BuildTarget,
    files: Sequence[tuple[str, Path]],
    options: BuildOptions,
    progress: bool,
    cache: Path | None,
    pool: WorkerPool,
) -> VocabularyTree:
    if cache is not None and not pool.shares_files:
        raise ValueError("a remote cluster's workers cannot write a feature cache on this machine")
    rng = np.random.default_rng(options.vocabulary.seed)
    sample = list(files)
    if len(sample) > options.train_images:
        sample = [
            sample[i] for i in sorted(rng.choice(len(sample), options.train_images, replace=False))
        ]
    quota = max(1, -(-options.vocabulary.max_training_descriptors // max(len(sample), 1)))
    seeds = rng.integers(2**31 - 1, size=len(sample))
    job = _Pass(options.indexing)
    items = [
        (image_id, str(path), str(cache / f"{i}.npz") if cache else "", int(seeds[i]), quota, job)
        for i, (image_id, path) in enumerate(sample)
    ]
    results = pool.map(
        _training_sample_one, items
    )  # the workers start (and copy the environment) first
    # The k-means engine takes seconds to import: here, while this process waits for the workers.
    engine = threading.Thread(target=import_kmeans, args=(options.vocabulary.kmeans,), daemon=True)
    engine.start()
    descriptor_sets = []
    for result in progress_bar(
        results, total=len(items), desc="features for vocabulary", unit="img", enabled=progress
    ):
        if isinstance(result, np.ndarray):
            descriptor_sets.append(result)
    engine.join()
    descriptors = sample_descriptors(
        descriptor_sets, options.vocabulary.max_training_descriptors, rng
    )
    tree = train_vocabulary(
        descriptors, options.vocabulary, progress=progress, map_tasks=pool.processes()
    )
    # One BLAS thread, as in the workers: the same bits, and BLAS threads waiting for work
    # cost several times these products on a busy machine.
    with one_thread("blas"):
        if options.descriptor_code is not None:
            tree = replace(tree, code=train_descriptor_code(descriptors, options.descriptor_code))
        if options.hamming is not None:
            tree = tree.with_hamming(descriptors, options.hamming)
    target.set_vocabulary(tree, IndexSettings(options.indexing, options.weighting))
    return tree


def build_folder(
    target: BuildTarget, root: Path, options: BuildOptions = BuildOptions(), progress: bool = True
) -> BuildSummary:
    """Index every image under `root`, named by its path relative to `root`."""
    return build_index(target, find_images(root), options, progress)


def build_index(
    target: BuildTarget,
    files: Sequence[tuple[str, Path]],
    options: BuildOptions = BuildOptions(),
    progress: bool = True,
) -> BuildSummary:
    """Index every `(image_id, path)` not yet in the index; train a vocabulary first if
    the index has none. Images are extracted with the settings the index records (for a
    new index, `options.indexing`). Safe to interrupt and re-run."""
    with (
        tempfile.TemporaryDirectory(prefix="viewfinder-build-") as cache,
        worker_pool(options) as pool,
    ):
        return _build_index(target, files, options, progress, Path(cache), pool)


def _build_index(
    target: BuildTarget,
    files: Sequence[tuple[str, Path]],
    options: BuildOptions,
    progress: bool,
    cache: Path,
    pool: WorkerPool,
) -> BuildSummary:
    start = time.perf_counter()
    summary = BuildSummary()
    # A name no backend can store as an image id (an undecodable file name, a path past
    # the id length) fails alone instead of stopping the build at its batch.
    unstorable = [
        (image_id, problem) for image_id, _ in files if (problem := image_id_problem(image_id))
    ]
    if unstorable:
        summary.failed += [
            (
                image_id.encode("utf-8", "backslashreplace").decode("utf-8"),
                f"its name cannot be an image id: {problem}",
            )
            for image_id, problem in unstorable
        ]
        files = [(image_id, path) for image_id, path in files if is_storable_image_id(image_id)]
    tree = target.tree
    cached: dict[str, str] = {}
    if tree is None:
        if not files:
            raise ValueError("no images to train a vocabulary on")
        # A sample that is the whole collection is extracted once, for training and indexing
        # (where the workers can write and read this process's files).
        reuse = len(files) <= options.train_images and pool.shares_files
        features = cache / "features"
        tree = _train_index(target, files, options, progress, features if reuse else None, pool)
        if reuse:  # the sample is `files`, in order; an image that failed has no file
            cached = {
                image_id: str(features / f"{i}.npz")
                for i, (image_id, _) in enumerate(files)
                if (features / f"{i}.npz").exists()
            }
        summary.trained = True
    done = target.live_image_ids()
    pending = [
        (image_id, str(path), cached.get(image_id, ""))
        for image_id, path in files
        if image_id not in done
    ]
    summary.skipped = len(files) - len(pending)
    if pending:
        job = _Pass(target.settings.indexing, pool.share(tree, cache / "tree"))
        _index_pending(
            target, [(*item, job) for item in pending], options.batch_size, pool, summary, progress
        )
    if target.needs_prepare():
        target.prepare()
    summary.seconds = time.perf_counter() - start
    return summary


def _index_pending(
    target: BuildTarget,
    items: Sequence[tuple[str, str, str, _Pass]],
    batch_size: int,
    pool: WorkerPool,
    summary: BuildSummary,
    progress: bool,
) -> None:
    """Index `items` in batches of at most `batch_size` committed entries."""
    batch: list[NewImage] = []
    with progress_bar(total=len(items), desc="indexing", unit="img", enabled=progress) as bar:
        for result in pool.map(_index_one, items):
            if isinstance(result, NewImage):
                batch.append(result)
            else:
                summary.failed.append(result)
            if len(batch) >= batch_size:
                summary.indexed += len(target.add_entries(batch))
                batch = []
            bar.update(1)
        summary.indexed += len(target.add_entries(batch))
