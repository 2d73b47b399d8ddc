#!/usr/bin/env python3
"""Time the training of a large vocabulary tree on real descriptors.

Usage:
    python benchmarks/vocabulary_training.py [IMAGES_DIR] [--images 240] [--descriptors 2000000]
                                             [--kmeans sklearn|faiss] [--workers 2] [--seed 0]

RootSIFT descriptors are extracted from `--images` photos drawn (seeded) from IMAGES_DIR
(default `../shared/benchmarks`, searched recursively), on the build's worker processes.
They are resampled with replacement to `--descriptors` rows, each with Gaussian noise of
σ = 0.01 and renormalised as RootSIFT is, then the default tree (branching 10, depth 6,
`--kmeans`) is trained on them with the bulk build's worker pool, as `viewfinder build`
trains it. Prints one JSON line: the descriptor counts, the extraction and training
seconds, the tree's leaves and nodes and the process's peak RSS.
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path

import numpy as np

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".webp", ".tif", ".tiff", ".bmp"}


def main() -> None:
    from viewfinder.indexer.build import _Workers, extract_many
    from viewfinder.indexer.vocabulary import VocabularyOptions
    from viewfinder.indexer.vocabulary_training import train_vocabulary

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "images",
        nargs="?",
        default=str(Path(__file__).resolve().parents[2] / "shared" / "benchmarks"),
    )
    parser.add_argument("--images", dest="num_images", type=int, default=240)
    parser.add_argument("--descriptors", type=int, default=2_000_000)
    parser.add_argument("--kmeans", choices=("sklearn", "faiss"), default="sklearn")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    paths = sorted(p for p in Path(args.images).rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES)
    if not paths:
        raise SystemExit(f"no images under {args.images}")
    rng = np.random.default_rng(args.seed)
    paths = [
        paths[i]
        for i in sorted(rng.choice(len(paths), min(args.num_images, len(paths)), replace=False))
    ]
    start = time.perf_counter()
    real = np.concatenate(
        [
            f.descriptors
            for f, _ in extract_many(paths, workers=args.workers, progress=False)
            if not isinstance(f, str)
        ]
    )
    extract_seconds = time.perf_counter() - start
    x = real[rng.integers(real.shape[0], size=args.descriptors)]
    x += rng.normal(scale=0.01, size=x.shape).astype(np.float32)
    np.maximum(x, 0, out=x)
    x /= np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)
    options = VocabularyOptions(
        max_training_descriptors=args.descriptors, kmeans=args.kmeans, seed=args.seed
    )
    with _Workers(args.workers) as pool:
        start = time.perf_counter()
        tree = train_vocabulary(x, options, progress=False, map_tasks=pool.processes())
        train_seconds = time.perf_counter() - start
    print(
        json.dumps(
            {
                "images": len(paths),
                "real_descriptors": int(real.shape[0]),
                "descriptors": int(x.shape[0]),
                "kmeans": tree.options.kmeans,
                "extract_seconds": round(extract_seconds, 1),
                "train_seconds": round(train_seconds, 1),
                "leaves": int(tree.num_words),
                "nodes": int(tree.centers.shape[0]),
                "depth": int(tree.options.depth),
                "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
                "peak_rss_mb_largest_worker": round(
                    resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024, 1
                ),
            }
        )
    )


if __name__ == "__main__":
    main()
