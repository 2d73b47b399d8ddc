"""Quality, speed and size among distractors (`viewfinder bench scale`).

Builds ONE index from the benchmarks' database images (named `<folder>/<path>`, as the
`viewfinder eval` job names them) plus `num_distractors` synthetic distractor images
(`viewfinder.service.evaluation.distractors`), runs every benchmark query exactly as `eval`
does, and reports `eval`'s figures together with the index's size per table and per image,
the build time and the peak memory (`viewfinder.service.evaluation.scale_report`).

Two kinds of distractors:

- real photographs (`as_photos`, `viewfinder.service.evaluation.real_distractors`): the
  photos of `distractor_images` indexed as themselves by the normal build (ids
  `distractor/<relative path>`), plus seeded perturbed views of them past the folder's
  size. The vocabulary is trained on the whole collection, as a user's build trains it
  (`vocabulary_from="collection"`), or on the benchmarks' images only (`"benchmarks"`);
- synthetic ones (`viewfinder.service.evaluation.distractors`): bags of real RootSIFT
  descriptors drawn from a pool of photos that are not in the benchmarks
  (`viewfinder.service.evaluation.distractor_pool`), with random keypoint geometry. The
  vocabulary is trained on the benchmarks' database images only, before any distractor is
  added.

`prepare` runs once at the end.

The job is resumable and re-runnable: its configuration is recorded in
`<workdir>/scale.json`; a re-run with the same benchmarks, seed, number of distractors and
distractor source reuses the index (writing nothing to it) and the cached query features,
and a run with another configuration, or on an index holding other images, is refused.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np

from viewfinder.indexer.build import BuildOptions
from viewfinder.service.evaluation.benchmark import Benchmark, load_benchmark
from viewfinder.service.evaluation.distractor_pool import DEMO_SOURCE, demo_pool, folder_pool
from viewfinder.service.evaluation.distractors import (
    DistractorOptions,
    DistractorSummary,
    add_distractors,
    distractor_id,
)
from viewfinder.service.evaluation.evaluate import (
    RANKING_LENGTH,
    benchmark_figures,
    query_features,
    run_queries,
    search_settings,
    stage_percentiles,
)
from viewfinder.service.evaluation.real_distractors import (
    DISTRACTOR_PREFIX,
    PhotoDistractors,
    photo_distractors,
)
from viewfinder.service.evaluation.scale_report import peak_rss_mb, table_sizes
from viewfinder.service.search.query import SearchOptions
from viewfinder.service.search.visual_index import VisualIndex

#: File in the work folder recording the configuration the index was built for.
MANIFEST_FILE = "scale.json"
#: Name of the index file in the work folder (the one `evaluate` uses).
INDEX_FILE = "index.sqlite"


class VocabularyFrom(str, Enum):
    """Which images a real-photo run trains its vocabulary on."""

    COLLECTION = "collection"  # the benchmarks' images and the distractors, as a user's build
    BENCHMARKS = "benchmarks"  # the benchmarks' images only, before any distractor


@dataclass(frozen=True)
class ScaleBenchmarkOptions:
    """Settings of a scale benchmark run."""

    # Distractor images added to the benchmarks' databases; with `as_photos`, 0 stands for
    # every photo of `distractor_images`.
    num_distractors: int = 10_000
    seed: int = 0  # seeds the pool views and every distractor
    search: SearchOptions = SearchOptions(top_k=RANKING_LENGTH)  # verification mode, shortlist…
    build: BuildOptions = BuildOptions()  # how the index is built (workers, batch size, vocabulary)
    distractors: DistractorOptions = DistractorOptions()
    # A folder of unrelated photos to draw descriptors from; None = the scikit-image photos.
    distractor_images: Path | None = None
    # Index the photos of `distractor_images` themselves (and views of them past their number)
    # instead of synthetic distractors.
    as_photos: bool = False
    vocabulary_from: VocabularyFrom = VocabularyFrom.COLLECTION  # with `as_photos`

    def __post_init__(self) -> None:
        object.__setattr__(self, "vocabulary_from", VocabularyFrom(self.vocabulary_from))
        if self.num_distractors < 0:
            raise ValueError("the number of distractors must be >= 0")
        if self.as_photos and self.distractor_images is None:
            raise ValueError("distractor photos need a folder of them (distractor_images)")


# -- the job --------------------------------------------------------------------------------
def _config(benchmarks: Sequence[Benchmark], options: ScaleBenchmarkOptions) -> dict[str, Any]:
    source = (
        str(Path(options.distractor_images).resolve()) if options.distractor_images else DEMO_SOURCE
    )
    config = {
        "benchmarks": [b.name for b in benchmarks],
        "num_distractors": options.num_distractors,
        "seed": options.seed,
        "distractor_source": source,
    }
    if options.as_photos:
        config.update(
            distractors="photos",
            vocabulary_from=options.vocabulary_from.value,
            vocabulary_depth=options.build.vocabulary.depth,
        )
    return config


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
    index_location: str | Path | None = None,
) -> dict[str, Any]:
    """Build (or reuse) the index of the benchmarks plus the distractors in `workdir` (or
    at `index_location`, a SQLite file or an SQLAlchemy URL, e.g. a PostgreSQL database;
    the work folder keeps the distractors and the query features either way), run every
    query and return the report (`evaluate`'s layout plus sizes, build times and memory;
    see the module docstring)."""
    benchmarks = [load_benchmark(Path(p)) for p in benchmark_paths]
    names = [b.name for b in benchmarks]
    if len(set(names)) != len(names) or len({b.folder_name for b in benchmarks}) != len(names):
        raise ValueError("benchmarks must have distinct names and folders")
    files = sorted({(b.qualify(p), b.image_path(p)) for b in benchmarks for p in b.database})
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    photos = None
    if options.as_photos:
        assert options.distractor_images is not None
        photos = photo_distractors(
            Path(options.distractor_images),
            options.num_distractors,
            options.seed,
            workdir / "distractor-views" / str(options.seed),
            frozenset(p.resolve() for _, p in files),
            progress,
        )
        distractor_ids = [image_id for image_id, _ in photos.files]
    else:
        distractor_ids = [distractor_id(options.seed, i) for i in range(options.num_distractors)]
    expected = {f[0] for f in files} | set(distractor_ids)
    config = _config(benchmarks, options)
    manifest = _check_manifest(workdir, config)
    with VisualIndex.create(index_location or workdir / INDEX_FILE) as index:
        others = sorted(index.live_image_ids() - expected)
        if others:
            raise ValueError(
                f"the work folder's index holds {len(others)} other images "
                f"(such as {others[0]!r}): another benchmark set, seed or number of distractors; "
                "use a new --workdir"
            )
        manifest.setdefault("config", config)
        _write_manifest(workdir, manifest)
        run = _Run(benchmarks, files, distractor_ids, expected, photos)
        return _run(run, index, workdir, options, manifest, progress)


@dataclass(frozen=True)
class _Run:
    """What a run indexes: the benchmarks, their database `files` `(id, path)`, the
    distractors' ids, every id `expected` in the index, and the distractor photos and views
    (None for synthetic distractors)."""

    benchmarks: list[Benchmark]
    files: list[tuple[str, Path]]
    distractor_ids: list[str]
    expected: set[str]
    photos: PhotoDistractors | None


def _run(
    run: _Run,
    index: VisualIndex,
    workdir: Path,
    options: ScaleBenchmarkOptions,
    manifest: dict[str, Any],
    progress: bool,
) -> dict[str, Any]:
    benchmarks, files, distractor_ids, expected = (
        run.benchmarks,
        run.files,
        run.distractor_ids,
        run.expected,
    )
    store = index.store
    generation_before = store.generation()
    start = time.perf_counter()
    together = run.photos is not None and options.vocabulary_from is VocabularyFrom.COLLECTION
    first = files + run.photos.files if together and run.photos is not None else files
    build_summary = index.build(first, options.build, progress)
    benchmark_seconds = time.perf_counter() - start

    live = index.live_image_ids()
    missing = [i for i, image_id in enumerate(distractor_ids) if image_id not in live]
    distractors = DistractorSummary()
    if run.photos is not None and missing:  # the distractors after a benchmark-trained tree
        t = time.perf_counter()
        later = index.build(run.photos.files, options.build, progress)
        distractors.generate_write_seconds = distractors.write_seconds = time.perf_counter() - t
        distractors.added = later.indexed
        build_summary.failed.extend(later.failed)
    elif missing:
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
    if run.photos is not None:  # a photo that cannot be decoded is reported, not indexed
        expected = expected - {image_id for image_id, _ in build_summary.failed}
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
        benchmarks,
        workdir,
        index.settings.indexing,
        options.build.workers,
        progress,
        options.search.grey_side,
    )
    outcomes = run_queries(benchmarks, index, features, options.search, progress)

    report: dict[str, Any] = {
        "benchmarks": benchmark_figures(benchmarks, outcomes),
        "settings": {
            **search_settings(options.search, tree),
            "num_distractors": len(distractor_ids),
            "seed": options.seed,
            "distractor_source": manifest["config"]["distractor_source"],
            **_distractor_settings(run, store, options),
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
        "backend": store.backend,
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


def _distractor_settings(run: _Run, store: Any, options: ScaleBenchmarkOptions) -> dict[str, Any]:
    """How the distractors were made, for the report: photos and views and their features
    per image, or the synthetic distractors' noise."""
    if run.photos is None:
        return {"distractors": "synthetic", "noise_sigma": options.distractors.noise_sigma}
    with store.read() as reader:
        records = reader.list_images(0, reader.count_images())
    counts = np.array(
        [r.num_features for r in records if r.image_id.startswith(DISTRACTOR_PREFIX)], np.int64
    )
    return {
        "distractors": "photos",
        "vocabulary_from": options.vocabulary_from.value,
        "num_photos": len(run.photos.photos),
        "num_views": len(run.photos.views),
        "distractor_features_per_image": {
            "mean": float(counts.mean()) if counts.size else None,
            "median": float(np.median(counts)) if counts.size else None,
            "min": int(counts.min()) if counts.size else None,
            "max": int(counts.max()) if counts.size else None,
        },
    }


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
