#!/usr/bin/env python3
"""The thresholds of the vote before verification: for each rule, the candidates a query
verifies in full and the relevant images it still verifies, on one index.

Usage:
    python benchmarks/vote_thresholds.py WORKDIR BENCHMARK [BENCHMARK ...]
        [--index LOCATION] [--rules HEAD:HEAD_VOTES:MIN_VOTES,…] [--step N] [--json OUT.json]

WORKDIR is a `viewfinder eval` work folder of the same benchmarks (its index, unless
`--index` names another, and its cached query features). Every `--step`-th query is
searched once, at the default search with the loosest of the rules (the widest head, the
fewest votes), and each candidate's weakly consistent votes and verification are kept. A
rule `(head, head_votes, min_votes)` (`PreverifyOptions`) verifies a subset of those
candidates, so its outcome is read from the same run: the candidates it verifies in full
(the fallback of an unsure ranking included, its candidates counted unverified when the
loose run did not verify them) and the relevant images it verifies (with at least
`min_inliers`). Prints a Markdown table, and writes the figures as JSON with `--json`.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path
from typing import NamedTuple

import numpy as np

from viewfinder.service.evaluation.benchmark import Benchmark, load_benchmark
from viewfinder.service.evaluation.evaluate import query_features
from viewfinder.service.search.preverify import PreverifyOptions, passes_vote
from viewfinder.service.search.query import Query, SearchOptions
from viewfinder.service.search.visual_index import VisualIndex

DEFAULT_RULES = "100:0:6,100:1:6,100:1:8,100:1:10,100:2:6,100:2:8,100:3:6"


class Candidate(NamedTuple):
    """A candidate of the loose run: its bag-of-words rank, weakly consistent votes,
    inliers (-1 when not verified) and whether it is relevant to the query."""

    rank: int
    votes: int
    inliers: int
    relevant: bool


def loose_run(
    index: VisualIndex, benchmark: Benchmark, workdir: Path, options: SearchOptions, step: int
) -> list[list[Candidate]]:
    """Every `step`-th query's candidates among the first `options.preverify.fallback`."""
    features = query_features([benchmark], workdir, index.settings.indexing, 1, progress=False)
    out = []
    for q in benchmark.queries[::step]:
        feats, _ = features[benchmark.qualify(q.image)]
        relevant = {benchmark.qualify(r) for r in q.relevant}
        with index.view() as view:
            query = Query.for_features(view, feats, options, q.roi, 0.0, index.verify_executor)
            query.run()
            ranking = query.rank()
            pks = ranking.pks[: options.preverify.fallback]
            votes = (
                ranking.votes.counts_of(pks) if ranking.votes is not None else np.zeros_like(pks)
            )
            query.read_records(pks)
        rows = []
        for rank, (pk, vote) in enumerate(zip(pks.tolist(), votes.tolist(), strict=True)):
            found, record = query.found.get(pk), query.records.get(pk)
            inliers = found.num_inliers if found is not None else -1
            rows.append(
                Candidate(rank, vote, inliers, bool(record and record.image_id in relevant))
            )
        out.append(rows)
    return out


def outcome(rows: list[Candidate], rule: PreverifyOptions, min_inliers: int) -> tuple[int, int]:
    """(candidates verified in full, relevant images verified) of one query under `rule`;
    `rows` in bag-of-words order (row i of rank i), as `loose_run` gives them."""
    votes = np.array([c.votes for c in rows], np.int64)
    passing = passes_vote(votes, rule) & (np.arange(len(rows)) < rule.candidates)
    run = [c for c, p in zip(rows, passing, strict=True) if p]
    if not any(c.inliers >= min_inliers for c in run):  # unsure: the fallback
        run += [c for c, p in zip(rows, passing, strict=True) if c.rank < rule.fallback and not p]
    return len(run), sum(c.relevant and c.inliers >= min_inliers for c in run)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("workdir", type=Path)
    parser.add_argument("benchmarks", type=Path, nargs="+")
    parser.add_argument("--index", help="the index (default: WORKDIR/index.sqlite)")
    parser.add_argument("--rules", default=DEFAULT_RULES, help="HEAD:HEAD_VOTES:MIN_VOTES,…")
    parser.add_argument("--step", type=int, default=1, help="every this many-th query")
    parser.add_argument("--json", type=Path, help="write the figures here")
    args = parser.parse_args(argv)
    base = SearchOptions().preverify
    try:
        rules = [
            replace(base, head=h, head_votes=hv, min_votes=mv)
            for h, hv, mv in (map(int, r.split(":")) for r in args.rules.split(","))
        ]
    except ValueError:
        parser.error(f"--rules: expected HEAD:HEAD_VOTES:MIN_VOTES,…, got {args.rules!r}")
    loosest = replace(
        base,
        head=max(r.head for r in rules),
        head_votes=min(r.head_votes for r in rules),
        min_votes=min(r.min_votes for r in rules),
    )
    options = SearchOptions(preverify=loosest)
    location = args.index or args.workdir / "index.sqlite"
    figures: dict[str, dict[str, dict[str, float]]] = {}
    with VisualIndex.open(location) as index:
        for path in args.benchmarks:
            benchmark = load_benchmark(path)
            runs = loose_run(index, benchmark, args.workdir, options, args.step)
            for rule in rules:
                name = f"{rule.head}:{rule.head_votes}:{rule.min_votes}"
                done = [outcome(rows, rule, options.min_inliers) for rows in runs]
                figures.setdefault(name, {})[benchmark.name] = {
                    "queries": len(done),
                    "verified_p50": float(np.median([n for n, _ in done])),
                    "verified_mean": float(np.mean([n for n, _ in done])),
                    "relevant_verified": int(sum(r for _, r in done)),
                }
    names = list(next(iter(figures.values())))
    print("| head : head votes : votes past it | " + " | ".join(names) + " |")
    print("|---|" + "---|" * len(names))
    for rule_name, per in figures.items():
        cells = [
            f"{f['verified_p50']:.0f} / {f['verified_mean']:.0f} / {f['relevant_verified']}"
            for f in per.values()
        ]
        print(f"| {rule_name} | " + " | ".join(cells) + " |")
    print(
        "\nEach cell: candidates verified in full per query, p50 / mean / relevant images verified."
    )
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
