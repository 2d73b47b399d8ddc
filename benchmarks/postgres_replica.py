#!/usr/bin/env python3
"""The ranking of a PostgreSQL replica against SQLite on one index: the rank stage's p50
over the benchmarks' queries, on the SQLite file, on a PostgreSQL copy of it ranking from
the inverted file held in memory (the default there), and on the same copy reading its
postings from the server; the time to load the inverted file into memory, and the time
the first query after 1 000 online adds takes to catch up.

Usage:
    python benchmarks/postgres_replica.py WORKDIR BENCHMARK [BENCHMARK ...] --url URL
        [--every 5] [--adds-from DIR] [--adds 1000]

WORKDIR is a `viewfinder eval` or `bench scale` work folder of the same benchmarks (its
`index.sqlite` and its cached query features). URL names a PostgreSQL database: when it
holds no index, the SQLite index is copied into it first (rows and pks as they are).
`--adds-from DIR` takes the images added one at a time, each its own write, after the
ranking figures (to a copy of nothing: they are deleted again afterwards). Prints one
JSON line.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from sqlalchemy import create_engine, func, insert, inspect, select, text

from viewfinder.indexer.image_files import find_images
from viewfinder.service.evaluation.benchmark import load_benchmark
from viewfinder.service.evaluation.evaluate import query_features
from viewfinder.service.search.query import Query, SearchOptions
from viewfinder.service.search.visual_index import VisualIndex
from viewfinder.storage.database import open_engine
from viewfinder.storage.schema import metadata

#: Rows copied per INSERT.
_BATCH = 2000


def copy_rows(source: str, target: str) -> float:
    """Copy every row of the index at `source` into the empty database `target`, keeping
    the pks and moving the pk sequences past them; seconds taken."""
    start = time.perf_counter()
    source_engine, target_engine = open_engine(source, create=False), open_engine(target)
    try:
        with source_engine.connect() as read, target_engine.begin() as write:
            for table in metadata.sorted_tables:
                result = read.execution_options(yield_per=_BATCH).execute(select(table))
                for rows in result.partitions(_BATCH):
                    write.execute(insert(table), [dict(r._mapping) for r in rows])
                for column in table.primary_key.columns:
                    if column.autoincrement is True:
                        top = write.execute(select(func.max(column))).scalar()
                        if top is not None:
                            write.execute(
                                text("SELECT setval(pg_get_serial_sequence(:t, :c), :v)"),
                                {"t": table.name, "c": column.name, "v": top},
                            )
    finally:
        source_engine.dispose()
        target_engine.dispose()
    return time.perf_counter() - start


def rank_p50(index: VisualIndex, features: list, repeats: int = 1) -> float:
    """p50 of the rank stage, ms, over `features` (after one warm-up query)."""
    times = []
    for i, feats in enumerate([features[0], *features] * repeats):
        with index.view() as view:
            query = Query.for_features(view, feats, SearchOptions())
            t = time.perf_counter()
            query.rank()
            if i:
                times.append((time.perf_counter() - t) * 1e3)
    return float(np.median(times))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("workdir", type=Path)
    parser.add_argument("benchmarks", type=Path, nargs="+")
    parser.add_argument("--url", required=True, help="a PostgreSQL database (SQLAlchemy URL)")
    parser.add_argument("--every", type=int, default=5, help="rank every N-th query")
    parser.add_argument("--adds-from", type=Path, help="images to add one at a time")
    parser.add_argument("--adds", type=int, default=1000)
    args = parser.parse_args(argv)
    benchmarks = [load_benchmark(p) for p in args.benchmarks]
    sqlite = str(args.workdir / "index.sqlite")
    report: dict = {}
    with VisualIndex.open(sqlite, resident_postings=False) as index:
        found = query_features(benchmarks, args.workdir, index.settings.indexing, 2, False)
        features = [found[name][0] for name in sorted(found)[:: args.every]]
        report["images"] = index.store.count_images()
        report["queries"] = len(features)
        report["sqlite_rank_p50_ms"] = round(rank_p50(index, features), 2)
    probe = create_engine(args.url)
    empty = not inspect(probe).has_table("meta")
    probe.dispose()
    if empty:
        report["copy_seconds"] = round(copy_rows(sqlite, args.url), 1)
    with VisualIndex.open(args.url, resident_postings=False) as database:
        report["postgres_database_rank_p50_ms"] = round(rank_p50(database, features), 2)
    with VisualIndex.open(args.url, resident_postings=True) as memory:
        start = time.perf_counter()
        memory.warm()
        report["resident_load_seconds"] = round(time.perf_counter() - start, 2)
        resident = memory._postings_history[-1]
        report["resident_bytes_per_image"] = round(resident.nbytes / report["images"], 1)
        report["resident_bytes_per_posting"] = round(resident.bytes_per_posting, 3)
        report["postgres_memory_rank_p50_ms"] = round(rank_p50(memory, features), 2)
        if args.adds_from is not None:
            report.update(_catch_up(memory, args.adds_from, args.adds))
    report["ratio_memory_to_sqlite"] = round(
        report["postgres_memory_rank_p50_ms"] / report["sqlite_rank_p50_ms"], 3
    )
    print(json.dumps(report))
    return 0


def _catch_up(index: VisualIndex, folder: Path, count: int) -> dict:
    """Add `count` images of `folder` one at a time, then time the view of the first query
    after them (the resident inverted file catching up), and delete them again."""
    entries, ids = [], []
    for image_id, path in find_images(folder):
        if len(entries) == count:
            break
        try:
            entry = index.prepare_entry(f"replica-adds/{image_id}", path.read_bytes())
        except ValueError:
            continue
        entries.append(entry)
    index.warm()
    start = time.perf_counter()
    for entry in entries:
        index.add_entry(entry)
        ids.append(entry.image_id)
    add_seconds = time.perf_counter() - start
    start = time.perf_counter()
    index.warm()
    catch_up = time.perf_counter() - start
    for image_id in ids:
        index.delete(image_id)
    return {
        "adds": len(ids),
        "adds_seconds": round(add_seconds, 1),
        "catch_up_after_adds_ms": round(catch_up * 1e3, 1),
    }


if __name__ == "__main__":
    raise SystemExit(main())
