#!/usr/bin/env python3
"""How many postings a query reads: the bag-of-words ranking of every `--every`-th query
of the benchmarks (by their qualified names, sorted), with the default search, on one
index.

Usage:
    python benchmarks/postings_per_query.py WORKDIR BENCHMARK [BENCHMARK ...] [--every 10]

WORKDIR is a `viewfinder eval` or `bench scale` work folder of the same benchmarks: its
`index.sqlite` and its cached query features. Prints one JSON line: the queries ranked,
the postings read at p50 and on average, and the p50 per indexed image.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from viewfinder.service.evaluation.benchmark import load_benchmark
from viewfinder.service.evaluation.evaluate import query_features
from viewfinder.service.search.query import Query, SearchOptions
from viewfinder.service.search.visual_index import VisualIndex


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("workdir", type=Path)
    parser.add_argument("benchmarks", type=Path, nargs="+")
    parser.add_argument("--every", type=int, default=10, help="rank every N-th query")
    args = parser.parse_args(argv)
    benchmarks = [load_benchmark(p) for p in args.benchmarks]
    with VisualIndex.open(args.workdir / "index.sqlite") as index:
        features = query_features(
            benchmarks, args.workdir, index.settings.indexing, 2, progress=False
        )
        images = index.store.count_images()
        counts = []
        for name in sorted(features)[:: args.every]:
            with index.view() as view:
                query = Query.for_features(view, features[name][0], SearchOptions())
                counts.append(query.rank().num_postings)
    p50 = float(np.median(counts))
    report = {
        "queries": len(counts),
        "images": images,
        "postings_p50": int(p50),
        "postings_mean": int(np.mean(counts)),
        "postings_p50_per_image": round(p50 / images, 2),
    }
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
