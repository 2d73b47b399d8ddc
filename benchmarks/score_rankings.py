#!/usr/bin/env python3
"""Independent mAP check of a rankings file against benchmark ground truth.

Usage:
    python score_rankings.py RANKINGS.tsv BENCHMARK [BENCHMARK ...]

RANKINGS.tsv has one line per returned image: ``query<TAB>rank<TAB>image<TAB>score``
(an optional header line whose rank field is not an integer is skipped). Names are
qualified as ``<benchmark folder>/<path>``; a query with a region is written
``<folder>/<path>#roi<i>``, ``i`` being its 0-based position in the benchmark's queries.
Each BENCHMARK is a benchmark.json or the folder holding it.

For each query the ranking (sorted by rank) has junk removed, and, when the benchmark's
queries are in the database, the query image itself removed from the ranking and from the
relevant set. Then

    AP = (1 / R) * sum_k P(k) * rel(k)

over the cleaned ranking (non-interpolated), R = number of relevant images. Queries absent
from the file score 0. mAP is the mean over all the benchmark's queries.

Standard library only.
"""

import json
import os
import sys
from collections import defaultdict


def read_rankings(path):
    rows = defaultdict(list)
    with open(path, encoding="utf-8") as handle:
        for number, line in enumerate(handle, 1):
            line = line.rstrip("\n").rstrip("\r")
            if not line.strip():
                continue
            fields = line.split("\t")
            if len(fields) < 3:
                sys.exit(f"{path}:{number}: expected query<TAB>rank<TAB>image<TAB>score")
            try:
                rank = float(fields[1])
            except ValueError:
                if number == 1:
                    continue  # header
                sys.exit(f"{path}:{number}: rank {fields[1]!r} is not a number")
            rows[fields[0]].append((rank, number, fields[2]))
    rankings = {}
    for query, items in rows.items():
        items.sort()
        ordered, seen = [], set()
        for _, _, image in items:
            if image in seen:
                print(f"warning: {query}: {image} listed twice; first kept", file=sys.stderr)
                continue
            seen.add(image)
            ordered.append(image)
        rankings[query] = ordered
    return rankings


def read_benchmark(path):
    if os.path.isdir(path):
        path = os.path.join(path, "benchmark.json")
    with open(path, encoding="utf-8") as handle:
        data = json.load(handle)
    folder = os.path.basename(os.path.dirname(os.path.abspath(path)))
    return folder, data


def ap_of(ranking, relevant, junk, self_name):
    drop = set(junk)
    rel = set(relevant)
    if self_name is not None:
        drop.add(self_name)
        rel.discard(self_name)
    if not rel:
        return None
    found = 0
    position = 0
    total = 0.0
    for image in ranking:
        if image in drop:
            continue
        position += 1
        if image in rel:
            found += 1
            total += found / position
    return total / len(rel)


def main(argv):
    if len(argv) < 3:
        sys.exit(__doc__)
    rankings = read_rankings(argv[1])
    used = set()
    for bench_path in argv[2:]:
        folder, data = read_benchmark(bench_path)
        in_db = bool(data.get("queries_in_database", False))
        q = lambda p, folder=folder: f"{folder}/{p}"  # noqa: E731
        aps, missing = [], []
        for index, query in enumerate(data["queries"]):
            name = q(query["image"])
            if query.get("roi") is not None:
                name = f"{name}#roi{index}"
            ranking = rankings.get(name)
            if ranking is None:
                missing.append(name)
                ranking = []
            else:
                used.add(name)
            ap = ap_of(
                ranking,
                [q(p) for p in query["relevant"]],
                [q(p) for p in (query.get("junk") or [])],
                q(query["image"]) if in_db else None,
            )
            if ap is None:
                print(f"warning: {name}: no relevant image; skipped", file=sys.stderr)
                continue
            aps.append(ap)
        m = sum(aps) / len(aps) if aps else float("nan")
        print(
            f"{data.get('name', folder)}\tfolder={folder}\tqueries={len(aps)}"
            f"\tmissing={len(missing)}\tmAP={m:.6f}"
        )
        if missing:
            shown = ", ".join(missing[:3]) + (" ..." if len(missing) > 3 else "")
            print(
                f"warning: {len(missing)} queries of {folder} absent from the rankings"
                f" (scored 0): {shown}",
                file=sys.stderr,
            )
    unused = sorted(set(rankings) - used)
    if unused:
        print(
            f"note: {len(unused)} queries in the rankings belong to no given benchmark,"
            f" e.g. {unused[0]}",
            file=sys.stderr,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
