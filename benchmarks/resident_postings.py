#!/usr/bin/env python3
"""The inverted file in memory (`ResidentPostings`) against the SQL read: its load time and
size, and the time to read a query's postings from each, on one index; and likewise the
keypoints and codes verification reads (`ResidentFeatures`).

Usage:
    python benchmarks/resident_postings.py WORKDIR_OR_INDEX [--queries 50] [--candidates 120]

WORKDIR_OR_INDEX is an index (a file or a database URL) or a work folder holding
`index.sqlite`. The queries are the distinct words of `--queries` indexed images, spread
over the index; each is read from SQL and from memory, in alternating order, and the two
results are checked equal field by field. Prints one JSON line: load seconds, the bytes in
memory per posting and per image (with the share of each array), the bytes per posting a
LEB128 varint code of the same pk gaps would take, and p50 read times in ms with their
ratio. Under `features`: the keypoints and codes in memory, their load seconds and bytes
per image, and the p50 time to read those of `--candidates` random live images (a
verification's reads) from SQL and from memory, checked equal.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from viewfinder.service.search.visual_index import VisualIndex
from viewfinder.storage.inverted_file import Postings
from viewfinder.storage.resident_features import ResidentFeatures
from viewfinder.storage.resident_postings import ResidentPostings

FIELDS = ("word_index", "image_pks", "tfs", "signatures", "geometry")


def assert_same(sql: Postings, memory: Postings) -> None:
    """The two reads are equal: values, dtypes and order, None where the other is None."""
    for name in FIELDS:
        a, b = getattr(sql, name), getattr(memory, name)
        assert (a is None) == (b is None), name
        if a is not None:
            assert a.dtype == b.dtype and np.array_equal(a, b), name


def varint_bytes(rows: list) -> int:
    """Bytes of the LEB128 varint code of the rows' pk gaps (the first pk from 0)."""
    pks = np.frombuffer(b"".join(r[1] for r in rows), "<i4").astype(np.int64)
    lengths = np.fromiter((len(r[1]) >> 2 for r in rows), np.int64, count=len(rows))
    gaps = np.diff(pks, prepend=0)
    starts = np.cumsum(lengths) - lengths
    gaps[starts] = pks[starts]
    return int(sum((gaps >= 1 << (7 * k)).sum() for k in range(5)) + (gaps == 0).sum())


def features_report(reader, reads: int, candidates: int) -> dict:
    """`ResidentFeatures` loaded through `reader`, and `reads` reads of the keypoints and
    codes of `candidates` random live images each, from SQL and from memory in alternating
    order, checked equal."""
    start = time.perf_counter()
    resident = ResidentFeatures.load(reader)
    load_seconds = time.perf_counter() - start
    live = np.array([pk for batch in reader.iter_live_pks() for pk in batch], np.int64)
    rng = np.random.default_rng(0)
    sql_ms, memory_ms = [], []
    for i in range(reads):
        pks = rng.choice(live, min(candidates, live.size), replace=False).tolist()
        for source in ("sql", "memory") if i % 2 == 0 else ("memory", "sql"):
            start = time.perf_counter()
            if source == "sql":
                sql = (reader.read_keypoints(pks), reader.read_descriptor_codes(pks))
                sql_ms.append(1000 * (time.perf_counter() - start))
            else:
                held = (
                    resident.keypoints(pks, reader.read_keypoints),
                    resident.descriptor_codes(pks, reader.read_descriptor_codes),
                )
                memory_ms.append(1000 * (time.perf_counter() - start))
        for a, b in zip(sql, held, strict=True):
            assert a.keys() == b.keys()
            for pk, value in a.items():
                pairs = (
                    zip(value, b[pk], strict=True) if isinstance(value, tuple) else [(value, b[pk])]
                )
                assert all(np.array_equal(x, y) for x, y in pairs)
    sql_p50, memory_p50 = float(np.median(sql_ms)), float(np.median(memory_ms))
    return {
        "images": len(resident),
        "load_s": round(load_seconds, 2),
        "bytes": resident.nbytes,
        "bytes_per_image": round(resident.nbytes / max(len(resident), 1), 1),
        "candidates": candidates,
        "sql_ms_p50": round(sql_p50, 2),
        "memory_ms_p50": round(memory_p50, 3),
        "equal": True,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("location", help="an index, or a work folder holding index.sqlite")
    parser.add_argument("--queries", type=int, default=50, help="indexed images to query with")
    parser.add_argument(
        "--candidates", type=int, default=120, help="images whose keypoints and codes a read takes"
    )
    args = parser.parse_args(argv)
    location = args.location  # a URL stays a string: a `Path` would fold its `//`
    if Path(location).is_dir():
        location = str(Path(location) / "index.sqlite")
    with VisualIndex.open(location) as index, index.store.read() as reader:
        index_name = index.store.display_url
        start = time.perf_counter()
        resident = ResidentPostings.load(reader)
        load_seconds = time.perf_counter() - start
        images = reader.count_images()
        varint = sum(varint_bytes(rows) for rows in reader.iter_posting_rows())
        every = max(images // max(args.queries, 1), 1)
        queries = [
            np.unique(words)
            for i, (_, words) in enumerate(reader.iter_image_words())
            if i % every == 0
        ][: args.queries]
        sql_ms, memory_ms, postings = [], [], []
        for i, words in enumerate(queries):
            for source in ("sql", "memory") if i % 2 == 0 else ("memory", "sql"):
                start = time.perf_counter()
                if source == "sql":
                    from_sql = reader.read_postings(words)
                    sql_ms.append(1000 * (time.perf_counter() - start))
                else:
                    from_memory = resident.read_postings(words)
                    memory_ms.append(1000 * (time.perf_counter() - start))
            assert_same(from_sql, from_memory)
            postings.append(from_sql.image_pks.size)
        features = features_report(reader, len(queries), args.candidates)
    num_postings = resident.num_postings
    memory = resident.memory()
    sql_p50, memory_p50 = float(np.median(sql_ms)), float(np.median(memory_ms))
    report = {
        "index": index_name,
        "images": images,
        "postings": num_postings,
        "parts": len(resident.parts),
        "load_s": round(load_seconds, 2),
        "bytes": resident.nbytes,
        "bytes_per_posting": round(resident.bytes_per_posting, 3),
        "bytes_per_image": round(resident.nbytes / max(images, 1), 1),
        "bytes_per_posting_by_field": {
            k: round(v / max(num_postings, 1), 3) for k, v in memory.items()
        },
        "varint_pk_bytes_per_posting": round(varint / max(num_postings, 1), 3),
        "queries": len(queries),
        "postings_per_query_p50": int(np.median(postings)),
        "sql_ms_p50": round(sql_p50, 2),
        "memory_ms_p50": round(memory_p50, 2),
        "speedup": round(sql_p50 / memory_p50, 1),
        "equal": True,
        "features": features,
    }
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
