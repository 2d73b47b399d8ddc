"""Quality, speed and size among distractors (`viewfinder bench scale`).

Builds ONE index from the benchmarks' database images (named `<folder>/<path>`, as the
`viewfinder eval` job names them) plus `num_distractors` synthetic distractor images, runs
every benchmark query exactly as `eval` does, and reports `eval`'s figures together with
the index's size per table and per image, the build time and the peak memory.

The vocabulary is trained on the benchmarks' database images only (as `eval` does),
before any distractor is added. Distractors must look like real images to the index, so
that they load the inverted file, the shortlist and verification like real junk:

- their descriptors are real RootSIFT rows drawn from a *pool* extracted (with the index's
  own settings) from photographs that are not in the benchmarks: by default seeded random
  views (homography, crop, scale) of the bundled scikit-image photos, or a user's folder
  of unrelated photos; each drawn row gets Gaussian noise (σ = `noise_sigma` per
  dimension; a random row of a seeded bank of normals, far cheaper than drawing 128
  normals per descriptor), is clipped at 0 (RootSIFT is non-negative) and renormalised to unit L2;
- the number of features of each distractor is drawn from the pool images' counts;
- geometry is random: x, y uniform over a random image size, size log-uniform, angle
  uniform;
- each gets a JPEG thumbnail of the index's size (a jittered pool view), so the thumbnails table has
  real-sized rows;
- they are quantised with the index's tree and written through the path of a real build
  (`entry_from_features` → `VisualIndex.add_entries` in batches of `BuildOptions.batch_size`,
  then `prepare`).

Distractor `i` of seed `s` is named `distractor/<s>/<i>` and is a function of `(s, i)`
only (its generator is seeded with both), whatever the number of worker processes.

The job is resumable and re-runnable: its configuration is recorded in
`<workdir>/scale.json`; a re-run with the same benchmarks, seed, number of distractors and
distractor source reuses the index (writing nothing to it) and the cached query features,
and a run with another configuration, or on an index holding other images, is refused.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import resource
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from sqlalchemy import LargeBinary, func, select

from viewfinder.indexer.build import BuildOptions, extract_many, find_images
from viewfinder.indexer.features import Features
from viewfinder.indexer.indexing import IndexingOptions, entry_from_features
from viewfinder.indexer.progress import progress_bar
from viewfinder.indexer.thread_limits import one_thread
from viewfinder.indexer.thumbnail import THUMBNAIL_QUALITY, make_thumbnail
from viewfinder.indexer.vocabulary import VocabularyTree
from viewfinder.service.evaluation.benchmark import Benchmark, load_benchmark
from viewfinder.service.evaluation.demo_collection import (
    DEMO_PHOTOS,
    DemoCollectionOptions,
    load_photo,
    random_homography,
)
from viewfinder.service.evaluation.evaluate import (
    RANKING_LENGTH,
    benchmark_figures,
    query_features,
    run_queries,
    search_settings,
    stage_percentiles,
)
from viewfinder.service.evaluation.report_table import format_number, format_table
from viewfinder.service.search.query import SearchOptions
from viewfinder.service.search.visual_index import VisualIndex
from viewfinder.storage.catalogue import NewImage
from viewfinder.storage.index_store import IndexStore
from viewfinder.storage.schema import metadata as schema_metadata

#: File in the work folder recording the configuration the index was built for.
MANIFEST_FILE = "scale.json"
#: Name of the index file in the work folder (the one `evaluate` uses).
INDEX_FILE = "index.sqlite"
#: Value of the `distractor_source` setting for the bundled scikit-image photos.
DEMO_SOURCE = "scikit-image demo photos"


def distractor_id(seed: int, i: int) -> str:
    """The image id of distractor `i` of seed `seed`."""
    return f"distractor/{seed}/{i}"


@dataclass(frozen=True)
class DistractorOptions:
    """How the descriptor pool and the distractor images are made."""

    pool_views: int = 120  # random views of the demo photos extracted for the pool
    pool_max_side: tuple[int, int] = (
        480,
        1024,
    )  # longest side of a pool view before warping, px range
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
    thumbnail_quality: int = (
        THUMBNAIL_QUALITY  # JPEG quality of the thumbnails (as `make_thumbnail`)
    )
    images_per_task: int = 25  # distractors generated per worker task
    # Distractors written per transaction: one posting row per distinct word of a batch, so
    # larger batches write fewer rows (8.3 against 11.6 ms per image at 1 000 against 200
    # images, measured on Zipf-distributed words).
    write_batch: int = 1000


@dataclass(frozen=True)
class ScaleBenchmarkOptions:
    """Settings of a scale benchmark run."""

    num_distractors: int = 10_000  # distractor images added to the benchmarks' databases
    seed: int = 0  # seeds the pool views and every distractor
    search: SearchOptions = SearchOptions(top_k=RANKING_LENGTH)  # verification mode, shortlist…
    build: BuildOptions = BuildOptions()  # how the index is built (workers, batch size, vocabulary)
    distractors: DistractorOptions = DistractorOptions()
    # A folder of unrelated photos to draw descriptors from; None = the scikit-image photos.
    distractor_images: Path | None = None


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
    source: str  # DEMO_SOURCE or the folder the photos came from
    # `(K, 128) float32` seeded standard-normal rows; a drawn descriptor gets σ times a random
    # one (gathering rows costs a fifth of drawing 128 normals per descriptor afresh).
    noise: np.ndarray


# -- the pool ---------------------------------------------------------------------------
def demo_pool_views(
    num_views: int,
    seed: int,
    options: DistractorOptions = DistractorOptions(),
    photos: Sequence[str] = DEMO_PHOTOS,
) -> Iterator[np.ndarray]:
    """`num_views` seeded views `(H, W, 3) uint8` BGR of the scikit-image photos: each a
    random crop, shrunk to a random size and warped by `random_homography`."""
    rng = np.random.default_rng([seed, 1])
    warp = DemoCollectionOptions(max_rotation=35.0, scale_range=(0.6, 1.2), max_perspective=6e-4)
    loaded: dict[str, np.ndarray] = {}
    for v in range(num_views):
        name = photos[v % len(photos)]
        if name not in loaded:
            loaded[name] = load_photo(name)
        photo = loaded[name]
        h, w = photo.shape[:2]
        cw, ch = (max(16, int(round(s * rng.uniform(options.pool_crop, 1.0)))) for s in (w, h))
        x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
        view = photo[y0 : y0 + ch, x0 : x0 + cw]
        side = rng.uniform(*options.pool_max_side)
        factor = side / max(cw, ch)
        view = cv2.resize(
            view,
            (max(16, round(cw * factor)), max(16, round(ch * factor))),
            interpolation=cv2.INTER_AREA if factor < 1 else cv2.INTER_LINEAR,
        )
        hom, size = random_homography(view.shape[1], view.shape[0], warp, rng)
        fill = tuple(int(c) for c in rng.integers(0, 256, 3))
        yield cv2.warpPerspective(
            view,
            hom,
            size,
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=fill,
        )


def _preview(data: bytes, side: int) -> np.ndarray | None:
    jpeg = make_thumbnail(data, side)
    if jpeg is None:
        return None
    return cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)


#: Rows of a pool's noise bank.
NOISE_ROWS = 1 << 16


def _pool_from(
    features: Sequence[Features], previews: Sequence[np.ndarray | None], source: str, seed: int
) -> DistractorPool:
    kept = [(f, p) for f, p in zip(features, previews) if f.num_features > 0]
    if not kept:
        raise ValueError(f"the distractor pool ({source}) has no features")
    thumbs = tuple(p for _, p in kept if p is not None) or (np.full((192, 256, 3), 128, np.uint8),)
    return DistractorPool(
        np.ascontiguousarray(np.concatenate([f.descriptors for f, _ in kept]), np.float32),
        np.array([f.num_features for f, _ in kept], np.int64),
        thumbs,
        source,
        np.random.default_rng([seed, 3]).standard_normal((NOISE_ROWS, 128), dtype=np.float32),
    )


def demo_pool(
    seed: int,
    indexing: IndexingOptions,
    folder: Path,
    options: DistractorOptions = DistractorOptions(),
    workers: int = 0,
    progress: bool = False,
) -> DistractorPool:
    """The pool of the seeded demo-photo views, written as JPEGs under `folder` and
    extracted with `indexing` (the index's settings) in parallel."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for v, view in enumerate(demo_pool_views(options.pool_views, seed, options)):
        path = folder / f"view{v:04d}.jpg"
        ok, data = cv2.imencode(".jpg", view, [cv2.IMWRITE_JPEG_QUALITY, 92])
        if not ok:
            raise OSError(f"cannot encode {path}")
        path.write_bytes(data.tobytes())
        paths.append(path)
    return _pool_from_files(paths, indexing, workers, progress, DEMO_SOURCE, seed)


def folder_pool(
    folder: Path,
    indexing: IndexingOptions,
    seed: int = 0,
    workers: int = 0,
    progress: bool = False,
    exclude: frozenset[Path] = frozenset(),
) -> DistractorPool:
    """The pool of every image under `folder` (a user's unrelated photos). Raises
    ValueError when one of them is a benchmark image (`exclude`, resolved paths)."""
    paths = [p for _, p in find_images(folder)]
    if not paths:
        raise ValueError(f"no images under {folder}")
    shared = [p for p in paths if p.resolve() in exclude]
    if shared:
        raise ValueError(f"--distractor-images must not hold benchmark images ({shared[0]} is one)")
    return _pool_from_files(paths, indexing, workers, progress, str(Path(folder).resolve()), seed)


def _pool_from_files(
    paths: Sequence[Path],
    indexing: IndexingOptions,
    workers: int,
    progress: bool,
    source: str,
    seed: int,
) -> DistractorPool:
    features, previews = [], []
    for path, (result, _) in zip(
        paths, extract_many(paths, indexing, workers, progress, desc="distractor pool")
    ):
        if isinstance(result, str):
            continue  # an unreadable photo is simply not in the pool
        features.append(result)
        previews.append(_preview(path.read_bytes(), indexing.thumbnail_side))
    return _pool_from(features, previews, source, seed)


# -- one distractor -----------------------------------------------------------------------
def distractor_features(
    rng: np.random.Generator, pool: DistractorPool, options: DistractorOptions = DistractorOptions()
) -> Features:
    """One distractor's features: `n` drawn from `pool.counts`, descriptors `(n, 128)
    float32` pool rows plus N(0, σ²) noise (σ times rows of `pool.noise`), clipped at 0 and
    renormalised to unit L2,
    random keypoints `(n, 4) float32` over a random image size."""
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
    global _worker_state
    cv2.setNumThreads(1)  # one process per core already
    one_thread(
        None
    )  # nor BLAS or OpenMP threads, for the worker's life: they would oversubscribe the cores
    _worker_state = (seed, pool, VocabularyTree.from_bytes(tree_bytes), indexing, options)


def _generate(indices: Sequence[int]) -> list[NewImage]:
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


# -- sizes and memory -----------------------------------------------------------------------
def table_sizes(store: IndexStore) -> tuple[dict[str, int], str]:
    """Bytes of each table of the index, and how they were measured.

    On SQLite with the `dbstat` virtual table: the pages of each table and of its indexes
    (`"dbstat"`). Otherwise the summed `length()` of each table's blob columns
    (`"blob_lengths"`: payload only, no row overhead, no indexes).
    """
    with store.engine.connect() as conn:
        if conn.dialect.name == "sqlite":
            try:
                pages = conn.exec_driver_sql(
                    "SELECT name, SUM(pgsize) FROM dbstat GROUP BY name"
                ).all()
            except Exception:  # noqa: BLE001 — SQLite built without SQLITE_ENABLE_DBSTAT_VTAB
                pages = None
            if pages is not None:
                owner = dict(
                    conn.exec_driver_sql(
                        "SELECT name, tbl_name FROM sqlite_master WHERE type IN ('table', 'index')"
                    ).all()
                )
                sizes: dict[str, int] = {}
                for name, size in pages:
                    table = owner.get(name, name)
                    sizes[table] = sizes.get(table, 0) + int(size or 0)
                return dict(sorted(sizes.items(), key=lambda kv: -kv[1])), "dbstat"
        sizes = {}
        for table in schema_metadata.sorted_tables:
            blobs = [c for c in table.columns if isinstance(c.type, LargeBinary)]
            if blobs:
                total = sum(
                    int(
                        conn.execute(
                            select(func.coalesce(func.sum(func.length(c)), 0))
                        ).scalar_one()
                    )
                    for c in blobs
                )
                sizes[table.name] = total
        return dict(sorted(sizes.items(), key=lambda kv: -kv[1])), "blob_lengths"


def peak_rss_mb() -> dict[str, float]:
    """Peak resident memory of this process and of its largest finished child, MB."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    return {"self": round(own, 1), "largest_child": round(children, 1)}


# -- the job --------------------------------------------------------------------------------
def _config(benchmarks: Sequence[Benchmark], options: ScaleBenchmarkOptions) -> dict[str, Any]:
    source = (
        str(Path(options.distractor_images).resolve()) if options.distractor_images else DEMO_SOURCE
    )
    return {
        "benchmarks": [b.name for b in benchmarks],
        "num_distractors": options.num_distractors,
        "seed": options.seed,
        "distractor_source": source,
    }


def _check_manifest(workdir: Path, config: dict[str, Any]) -> dict[str, Any]:
    """The recorded manifest (empty when none); ValueError when it is for another run."""
    path = workdir / MANIFEST_FILE
    if not path.exists():
        return {}
    manifest = json.loads(path.read_text())
    recorded = manifest.get("config", {})
    if recorded != config:
        differ = ", ".join(
            f"{k} {recorded.get(k)!r} (asked {config[k]!r})"
            for k in config
            if recorded.get(k) != config[k]
        )
        raise ValueError(
            f"{workdir} holds a scale benchmark index built for another configuration: {differ}; "
            "use a new --workdir"
        )
    return manifest


def _write_manifest(workdir: Path, manifest: dict[str, Any]) -> None:
    (workdir / MANIFEST_FILE).write_text(json.dumps(manifest, indent=2))


def run_scale_benchmark(
    benchmark_paths: Sequence[Path],
    workdir: Path,
    options: ScaleBenchmarkOptions = ScaleBenchmarkOptions(),
    progress: bool = True,
) -> dict[str, Any]:
    """Build (or reuse) the index of the benchmarks plus the distractors in `workdir`,
    run every query and return the report (`evaluate`'s layout plus sizes, build times and
    memory; see the module docstring)."""
    if options.num_distractors < 0:
        raise ValueError("the number of distractors must be >= 0")
    benchmarks = [load_benchmark(Path(p)) for p in benchmark_paths]
    names = [b.name for b in benchmarks]
    if len(set(names)) != len(names) or len({b.folder_name for b in benchmarks}) != len(names):
        raise ValueError("benchmarks must have distinct names and folders")
    files = sorted({(b.qualify(p), b.image_path(p)) for b in benchmarks for p in b.database})
    distractor_ids = [distractor_id(options.seed, i) for i in range(options.num_distractors)]
    expected = {f[0] for f in files} | set(distractor_ids)
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    config = _config(benchmarks, options)
    manifest = _check_manifest(workdir, config)
    with VisualIndex.create(workdir / INDEX_FILE) as index:
        others = sorted(index.live_image_ids() - expected)
        if others:
            raise ValueError(
                f"the work folder's index holds {len(others)} other images (such as {others[0]!r}): "
                "another benchmark set, seed or number of distractors; use a new --workdir"
            )
        manifest.setdefault("config", config)
        _write_manifest(workdir, manifest)
        return _run(
            benchmarks, files, distractor_ids, expected, index, workdir, options, manifest, progress
        )


def _run(
    benchmarks: list[Benchmark],
    files: list[tuple[str, Path]],
    distractor_ids: list[str],
    expected: set[str],
    index: VisualIndex,
    workdir: Path,
    options: ScaleBenchmarkOptions,
    manifest: dict[str, Any],
    progress: bool,
) -> dict[str, Any]:
    store = index.store
    generation_before = store.generation()
    start = time.perf_counter()
    build_summary = index.build(files, options.build, progress)
    benchmark_seconds = time.perf_counter() - start

    live = index.live_image_ids()
    missing = [i for i, image_id in enumerate(distractor_ids) if image_id not in live]
    distractors = DistractorSummary()
    if missing:
        t = time.perf_counter()
        indexing = index.settings.indexing
        if options.distractor_images:
            exclude = frozenset(p.resolve() for _, p in files)
            pool = folder_pool(
                Path(options.distractor_images),
                indexing,
                options.seed,
                options.build.workers,
                progress,
                exclude,
            )
        else:
            pool = demo_pool(
                options.seed,
                indexing,
                workdir / "distractor-pool" / str(options.seed),
                options.distractors,
                options.build.workers,
                progress,
            )
        distractors.pool_seconds = time.perf_counter() - t
        distractors.pool_images = int(pool.counts.size)
        distractors.pool_feature_counts = {
            "min": int(pool.counts.min()),
            "median": float(np.median(pool.counts)),
            "max": int(pool.counts.max()),
        }
        add_distractors(
            index,
            missing,
            pool,
            options.seed,
            options.distractors,
            options.build,
            progress,
            distractors,
        )
    if index.needs_prepare():
        t = time.perf_counter()
        index.prepare()
        distractors.prepare_seconds = time.perf_counter() - t
    live = index.live_image_ids()
    if live != expected:
        raise ValueError(
            f"the work folder's index holds {len(live)} images, not the {len(expected)} expected; "
            "use a new --workdir"
        )
    built_now = store.generation() != generation_before
    if built_now:
        manifest["build"] = _build_record(
            build_summary, benchmark_seconds, distractors, len(missing)
        )
        _write_manifest(workdir, manifest)

    tree = index.require_tree()
    features = query_features(
        benchmarks, workdir, index.settings.indexing, options.build.workers, progress
    )
    outcomes = run_queries(benchmarks, index, features, options.search, progress)

    report: dict[str, Any] = {
        "benchmarks": benchmark_figures(benchmarks, outcomes),
        "settings": {
            **search_settings(options.search, tree),
            "num_distractors": len(distractor_ids),
            "seed": options.seed,
            "distractor_source": manifest["config"]["distractor_source"],
            "noise_sigma": options.distractors.noise_sigma,
        },
    }
    all_rows = [o for rows in outcomes.values() for o in rows]
    report["timing_ms"] = stage_percentiles(all_rows)

    num_images = store.count_images()
    size = store.size_bytes()
    tables, method = table_sizes(store)
    total = size if size is not None else sum(tables.values())
    report["index"] = {
        "images": num_images,
        "bytes": size,
        "bytes_per_image": (size / max(num_images, 1)) if size else None,
        "built_now": build_summary.indexed + distractors.added,
        "failed": build_summary.failed,
    }
    report["num_images"] = num_images
    report["num_benchmark_images"] = len(files)
    report["num_distractors"] = len(distractor_ids)
    report["index_bytes"] = {
        "total": total,
        "tables": tables,
        "method": method,
        "unaccounted": total - sum(tables.values()) if method == "dbstat" else None,
    }
    report["bytes_per_image"] = {
        "total": total / max(num_images, 1),
        "tables": {k: v / max(num_images, 1) for k, v in tables.items()},
    }
    report["build_seconds"] = _build_seconds(manifest.get("build"), built_now)
    report["peak_rss_mb"] = peak_rss_mb()
    return report


def _build_record(
    build_summary: Any, benchmark_seconds: float, distractors: DistractorSummary, num_added: int
) -> dict[str, Any]:
    return {
        "benchmark_images": {
            "seconds": benchmark_seconds,
            "trained": build_summary.trained,
            "indexed": build_summary.indexed,
        },
        "distractors": {
            "seconds": distractors.seconds,
            "added": num_added,
            "pool_images": distractors.pool_images,
            "pool_seconds": distractors.pool_seconds,
            "pool_feature_counts": distractors.pool_feature_counts,
            "generate_write_seconds": distractors.generate_write_seconds,
            "write_seconds": distractors.write_seconds,
            "prepare_seconds": distractors.prepare_seconds,
            "images_per_s": (
                num_added / distractors.generate_write_seconds
                if num_added and distractors.generate_write_seconds
                else None
            ),
        },
    }


def _build_seconds(record: dict[str, Any] | None, built_now: bool) -> dict[str, Any]:
    """Build times of the run that last wrote to the index (`built_now`: this one)."""
    if not record:
        return {"built_now": built_now}
    bench, dis = record["benchmark_images"]["seconds"], record["distractors"]["seconds"]
    total = bench + dis
    return {
        "total": total,
        "benchmark_images": bench,
        "distractors": dis,
        "distractor_share": dis / total if total else None,
        "built_now": built_now,
        "trained_vocabulary": record["benchmark_images"]["trained"],
        "detail": record,
    }


# -- the summary ----------------------------------------------------------------------------
def _fmt(value: Any, digits: int = 3) -> str:
    return format_number(value, digits)


def format_summary(report: dict[str, Any]) -> str:
    """A one-screen text summary of `report`: the table of `viewfinder eval`
    (`viewfinder.service.evaluation.report_table`), then sizes, build times and memory."""
    s = report["settings"]
    lines = [
        format_table(
            report,
            lambda r: [
                f"{r['num_images']} images ({r['num_benchmark_images']} benchmark + {r['num_distractors']} distractors, "
                f"seed {s['seed']}), {s['vocabulary_words']} words, verify {s['verify']}, matching {s['matching']}"
            ],
        )
    ]
    per = report["bytes_per_image"]
    lines.append(
        f"index {report['index_bytes']['total'] / 2**20:.1f} MiB, {per['total'] / 1024:.1f} KiB per image "
        f"({report['index_bytes']['method']}): "
        + ", ".join(f"{k} {v / 1024:.1f}" for k, v in per["tables"].items() if v >= 1)
    )
    b = report["build_seconds"]
    if "total" in b:
        d = b["detail"]["distractors"]
        lines.append(
            f"build {b['total']:.0f} s: benchmark images {b['benchmark_images']:.0f} s "
            f"(vocabulary trained: {b['trained_vocabulary']}), distractors {b['distractors']:.0f} s "
            f"({_fmt(b['distractor_share'], 2)} of it; pool {d['pool_seconds']:.0f} s, "
            f"{_fmt(d['images_per_s'], 1)} img/s generated and written, of which writing "
            f"{d['write_seconds']:.0f} s, prepare {d['prepare_seconds']:.0f} s)"
            + ("" if b["built_now"] else " — index reused")
        )
    else:
        lines.append("build: index reused (no build record)")
    rss = report["peak_rss_mb"]
    lines.append(f"peak RSS {rss['self']:.0f} MB (largest worker {rss['largest_child']:.0f} MB)")
    return "\n".join(lines)
