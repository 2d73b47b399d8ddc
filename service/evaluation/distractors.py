"""Synthetic distractor images for `viewfinder bench scale`: index entries that load the
inverted file, the shortlist and verification like real junk, made from a `DistractorPool` of
real descriptors (`viewfinder.service.evaluation.distractor_pool` makes pools) and written
through the path of a real build.

- their descriptors are real RootSIFT rows drawn from the pool, each with Gaussian noise
  (σ = `noise_sigma` per dimension; a random row of a seeded bank of normals, far cheaper
  than drawing 128 normals per descriptor), clipped at 0 (RootSIFT is non-negative) and
  renormalised to unit L2;
- the number of features of each distractor is drawn from the pool images' counts;
- geometry is random: x, y uniform over a random image size, size log-uniform, angle
  uniform;
- each gets a JPEG thumbnail of the index's size (a jittered pool preview), so the
  thumbnails table has real-sized rows;
- they are quantised with the index's tree and written through the path of a real build
  (`entry_from_features` → `VisualIndex.add_entries` in batches of
  `DistractorOptions.write_batch`).

Distractor `i` of seed `s` is named `distractor/<s>/<i>` and is a function of `(s, i)`
only (its generator is seeded with both), whatever the number of worker processes.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from viewfinder.indexer.build import BuildOptions
from viewfinder.indexer.features import Features
from viewfinder.indexer.indexing import IndexingOptions, entry_from_features
from viewfinder.indexer.progress import progress_bar
from viewfinder.indexer.thread_limits import one_thread
from viewfinder.indexer.thumbnail import THUMBNAIL_QUALITY
from viewfinder.indexer.vocabulary import VocabularyTree
from viewfinder.service.search.visual_index import VisualIndex
from viewfinder.storage.catalogue import NewImage


def distractor_id(seed: int, i: int) -> str:
    """The image id of distractor `i` of seed `seed`."""
    return f"distractor/{seed}/{i}"


@dataclass(frozen=True)
class DistractorOptions:
    """How the descriptor pool and the distractor images are made."""

    pool_views: int = 120  # random views of the demo photos extracted for the pool
    # Longest side of a pool view before warping, px range.
    pool_max_side: tuple[int, int] = (480, 1024)
    pool_crop: float = 0.55  # smallest kept share of each side of a pool view's photo, ratio
    noise_sigma: float = 0.02  # Gaussian noise added to each drawn descriptor dimension
    # Distractor image sizes (width, height) px, one drawn per image.
    image_sizes: tuple[tuple[int, int], ...] = (
        (1024, 768),
        (768, 1024),
        (1024, 683),
        (683, 1024),
        (1024, 576),
        (800, 800),
    )
    keypoint_size: tuple[float, float] = (2.0, 60.0)  # range of the log-uniform keypoint size, px
    # JPEG quality of the thumbnails (as `make_thumbnail`).
    thumbnail_quality: int = THUMBNAIL_QUALITY
    images_per_task: int = 25  # distractors generated per worker task
    # Distractors written per transaction: one posting row per distinct word of a batch, so
    # larger batches write fewer rows per image.
    write_batch: int = 1000


@dataclass(frozen=True)
class DistractorPool:
    """Real descriptors to draw distractors from.

    `descriptors` `(M, 128) float32` unit-L2 RootSIFT rows of all pool images, `counts`
    `(P,) int64` features of each pool image (> 0), `thumbnails` small BGR previews
    `(h, w, 3) uint8` of the pool images (≤ the index's thumbnail side).
    """

    descriptors: np.ndarray
    counts: np.ndarray
    thumbnails: tuple[np.ndarray, ...]
    source: str  # `distractor_pool.DEMO_SOURCE` or the folder the photos came from
    # `(K, 128) float32` seeded standard-normal rows; a drawn descriptor gets σ times a random
    # one (gathering rows is far cheaper than drawing 128 normals per descriptor afresh).
    noise: np.ndarray


# -- one distractor -----------------------------------------------------------------------
def distractor_features(
    rng: np.random.Generator, pool: DistractorPool, options: DistractorOptions = DistractorOptions()
) -> Features:
    """One distractor's features: `n` drawn from `pool.counts`, descriptors `(n, 128)
    float32` pool rows plus N(0, σ²) noise (σ times rows of `pool.noise`), clipped at 0 and
    renormalised to unit L2, random keypoints `(n, 4) float32` (x, y, size px, angle °)
    over a random image size."""
    n = int(pool.counts[rng.integers(pool.counts.size)])
    width, height = options.image_sizes[int(rng.integers(len(options.image_sizes)))]
    rows = pool.descriptors[rng.integers(0, pool.descriptors.shape[0], n)]
    d = pool.noise[rng.integers(0, pool.noise.shape[0], n)]
    d *= np.float32(options.noise_sigma)
    d += rows
    np.maximum(d, 0.0, out=d)
    norms = np.sqrt(np.einsum("ij,ij->i", d, d))
    flat = norms <= 1e-12  # all noise below zero: keep the pool row (practically never)
    if flat.any():
        d[flat], norms[flat] = rows[flat], 1.0
    d /= norms[:, None]
    keypoints = np.empty((n, 4), np.float32)
    keypoints[:, 0] = rng.uniform(0, width, n)
    keypoints[:, 1] = rng.uniform(0, height, n)
    low, high = np.log(options.keypoint_size[0]), np.log(options.keypoint_size[1])
    keypoints[:, 2] = np.exp(rng.uniform(low, high, n))
    keypoints[:, 3] = rng.uniform(0, 360, n)
    return Features(keypoints, d, int(width), int(height), 1.0)


def distractor_thumbnail(
    rng: np.random.Generator,
    pool: DistractorPool,
    side: int,
    options: DistractorOptions = DistractorOptions(),
) -> bytes:
    """A JPEG of at most `side` px: a random crop of a pool preview, maybe mirrored, tinted."""
    image = pool.thumbnails[int(rng.integers(len(pool.thumbnails)))]
    h, w = image.shape[:2]
    ch, cw = max(1, int(h * rng.uniform(0.8, 1.0))), max(1, int(w * rng.uniform(0.8, 1.0)))
    y0, x0 = int(rng.integers(h - ch + 1)), int(rng.integers(w - cw + 1))
    image = image[y0 : y0 + ch, x0 : x0 + cw]
    if rng.random() < 0.5:
        image = image[:, ::-1]
    image = cv2.multiply(
        np.ascontiguousarray(image),
        tuple(float(g) for g in rng.uniform(0.7, 1.3, 3)) + (0.0,),
        dtype=cv2.CV_8U,
    )
    scale = side / max(image.shape[:2])
    if scale < 1:
        image = cv2.resize(
            image,
            (max(1, round(image.shape[1] * scale)), max(1, round(image.shape[0] * scale))),
            interpolation=cv2.INTER_AREA,
        )
    ok, data = cv2.imencode(
        ".jpg", np.ascontiguousarray(image), [cv2.IMWRITE_JPEG_QUALITY, options.thumbnail_quality]
    )
    if not ok:
        raise OSError("cannot encode a distractor thumbnail")
    return data.tobytes()


def distractor_entry(
    seed: int,
    i: int,
    pool: DistractorPool,
    tree: VocabularyTree,
    indexing: IndexingOptions,
    options: DistractorOptions = DistractorOptions(),
) -> NewImage:
    """Distractor `i` of `seed`, quantised with `tree`, ready for `add_entries`."""
    rng = np.random.default_rng([seed, 2, i])
    features = distractor_features(rng, pool, options)
    thumbnail = (
        distractor_thumbnail(rng, pool, indexing.thumbnail_side, options)
        if indexing.thumbnails
        else None
    )
    return entry_from_features(
        distractor_id(seed, i),
        features,
        tree,
        thumbnail_jpeg=thumbnail,
        metadata={"distractor": True},
    )


# -- generation in worker processes ---------------------------------------------------------
_worker_state: (
    tuple[int, DistractorPool, VocabularyTree, IndexingOptions, DistractorOptions] | None
) = None


def _init_generator(
    seed: int,
    pool: DistractorPool,
    tree_bytes: bytes,
    indexing: IndexingOptions,
    options: DistractorOptions,
) -> None:
    """A generator process's state, and its threads held to one: there is one process per
    core already, and more threads (OpenCV's, BLAS's, OpenMP's) would oversubscribe the
    cores, for the worker's whole life."""
    global _worker_state
    cv2.setNumThreads(1)
    one_thread(None)
    _worker_state = (seed, pool, VocabularyTree.from_bytes(tree_bytes), indexing, options)


def _generate(indices: Sequence[int]) -> list[NewImage]:
    """The entries of distractors `indices`, in a generator process."""
    assert _worker_state is not None
    seed, pool, tree, indexing, options = _worker_state
    return [distractor_entry(seed, i, pool, tree, indexing, options) for i in indices]


def generate_distractors(
    indices: Sequence[int],
    seed: int,
    pool: DistractorPool,
    tree: VocabularyTree,
    indexing: IndexingOptions,
    options: DistractorOptions = DistractorOptions(),
    workers: int = 0,
) -> Iterator[list[NewImage]]:
    """Entries of the distractors `indices`, in order, in groups of `images_per_task`,
    generated by `workers` processes (0 = one per core; 1 = in this process)."""
    tasks = [
        list(indices[s : s + options.images_per_task])
        for s in range(0, len(indices), options.images_per_task)
    ]
    workers = workers or os.cpu_count() or 1
    if workers == 1 or len(tasks) <= 1:
        for task in tasks:
            yield [distractor_entry(seed, i, pool, tree, indexing, options) for i in task]
        return
    ctx = mp.get_context("spawn")  # no fork of a process holding database connections
    with ctx.Pool(
        workers,
        initializer=_init_generator,
        initargs=(seed, pool, tree.to_bytes(), indexing, options),
    ) as workers_pool:
        yield from workers_pool.imap(_generate, tasks)


@dataclass
class DistractorSummary:
    """What adding the distractors took (seconds). Generation runs in worker processes while
    this process writes, so `generate_write_seconds` is the longer of the two, about."""

    added: int = 0
    pool_images: int = 0
    pool_seconds: float = 0.0  # making and extracting the pool
    generate_write_seconds: float = 0.0  # generation (in workers) overlapped with writing
    write_seconds: float = 0.0  # inside `add_entries`
    prepare_seconds: float = 0.0
    pool_feature_counts: dict[str, float] = field(default_factory=dict)

    @property
    def seconds(self) -> float:
        return self.pool_seconds + self.generate_write_seconds + self.prepare_seconds


def add_distractors(
    index: VisualIndex,
    indices: Sequence[int],
    pool: DistractorPool,
    seed: int,
    options: DistractorOptions,
    build: BuildOptions,
    progress: bool,
    summary: DistractorSummary,
) -> None:
    """Generate and write distractors `indices` in batches of `options.write_batch`."""
    tree = index.require_tree()
    start = time.perf_counter()
    batch: list[NewImage] = []
    bar = progress_bar(total=len(indices), desc="distractors", unit="img", enabled=progress)

    def flush() -> None:
        nonlocal batch
        t = time.perf_counter()
        summary.added += len(index.add_entries(batch))
        summary.write_seconds += time.perf_counter() - t
        batch = []

    for entries in generate_distractors(
        indices, seed, pool, tree, index.settings.indexing, options, build.workers
    ):
        batch.extend(entries)
        bar.update(len(entries))
        if len(batch) >= options.write_batch:
            flush()
    if batch:
        flush()
    bar.close()
    summary.generate_write_seconds = time.perf_counter() - start
