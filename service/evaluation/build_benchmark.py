"""Bulk-build throughput against pure SIFT extraction (`viewfinder bench build`).

Runs, one after the other in the same process and on the same cores:

1. pure extraction: every image of the folder decoded and described (SIFT/RootSIFT) by
   the build's own worker pool, nothing else;
2. a full build of the folder into a new index, vocabulary training included;
3. a build of the folder into another new index that is given the vocabulary trained in
   step 2, i.e. the cost of indexing alone (quantisation, codes, thumbnails, writes,
   prepare).

Throughputs are images per second; the ratios say how close a build comes to the cost
of extraction, which no build can beat.
"""

from __future__ import annotations

import resource
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from viewfinder.indexer.build import BuildOptions, extract_many
from viewfinder.indexer.image_files import find_images
from viewfinder.service.search.visual_index import VisualIndex


@dataclass(frozen=True)
class BuildBenchmarkOptions:
    """What is built, and how."""

    build: BuildOptions = BuildOptions()  # the build's settings (workers, vocabulary…)


def _peak_rss_mb() -> dict[str, float]:
    """Peak resident memory of this process and of its largest finished child, MB."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    return {"peak_rss_mb": round(own, 1), "peak_worker_rss_mb": round(children, 1)}


def run_build_benchmark(
    folder: Path,
    options: BuildBenchmarkOptions = BuildBenchmarkOptions(),
    workdir: Path | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Time the three runs above on `folder`; returns the figures as a dict."""
    files = find_images(folder)
    if not files:
        raise ValueError(f"no images under {folder}")
    build = options.build
    start = time.perf_counter()
    failed = sum(
        isinstance(f, str)
        for f, _ in extract_many(
            [path for _, path in files], build.indexing, build.workers, progress, desc="SIFT only"
        )
    )
    sift_seconds = time.perf_counter() - start
    if workdir is not None:
        workdir.mkdir(parents=True, exist_ok=True)  # a new folder is made, as `eval` makes its own
    with tempfile.TemporaryDirectory(dir=workdir) as tmp:
        with VisualIndex.create(Path(tmp) / "trained.sqlite") as first:
            start = time.perf_counter()
            trained = first.build(files, build, progress)
            with_training = time.perf_counter() - start
            tree, settings = first.require_tree(), first.settings
        with VisualIndex.create(Path(tmp) / "indexed.sqlite") as second:
            second.set_vocabulary(tree, settings)
            start = time.perf_counter()
            indexed = second.build(files, build, progress)
            without_training = time.perf_counter() - start
    n = len(files)
    sift_rate = (n - failed) / sift_seconds
    build_rate = indexed.indexed / without_training
    return {
        "folder": str(folder),
        "images": n,
        "failed": failed,
        "workers": build.workers,
        "vocabulary_words": tree.num_words,
        "vocabulary_depth": tree.options.depth,
        "vocabulary_kmeans": tree.options.kmeans,
        "sift_seconds": round(sift_seconds, 2),
        "sift_images_per_s": round(sift_rate, 2),
        "build_seconds": round(without_training, 2),
        "build_images_per_s": round(build_rate, 2),
        "ratio": round(build_rate / sift_rate, 3),
        "build_with_training_seconds": round(with_training, 2),
        "build_with_training_images_per_s": round(trained.indexed / with_training, 2),
        "ratio_with_training": round(trained.indexed / with_training / sift_rate, 3),
        **_peak_rss_mb(),
    }
