#!/usr/bin/env python3
"""What each part of the ranking buys: bag-of-words and verified figures of every
benchmark for each ranking component on its own and together, on one index.

Usage:
    python benchmarks/ranking_components.py WORKDIR BENCHMARK [BENCHMARK ...]
        [--index LOCATION] [--verify ransac|hough] [--variants NAME,NAME,…] [--bow-only NAME,…]
        [--json OUT.json]

WORKDIR is a `viewfinder eval` work folder of the same benchmarks (its index, unless
`--index` names another, and its cached query features: run `viewfinder eval` once first).
Every variant ranks the whole collection, and mAP is also given on the rankings cut at
100 images (`mAP_at_100`), as `viewfinder eval` reports it. Variants named in `--bow-only`
skip verification (their verified columns are left empty). Prints a Markdown table (and
writes the figures as JSON with `--json`).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

from viewfinder.service.evaluation.benchmark import load_benchmark
from viewfinder.service.evaluation.evaluate import (
    RANKING_LENGTH,
    benchmark_figures,
    query_features,
    run_queries,
)
from viewfinder.service.search.query import SearchOptions
from viewfinder.service.search.scoring import ScoringOptions
from viewfinder.service.search.verification import VerifyMode
from viewfinder.service.search.visual_index import VisualIndex

#: Hamming embedding with nothing else: the base every variant adds to.
_HE = ScoringOptions(burstiness=False, inter_burstiness=False, tfidf_weight=0.0)
_BEFORE = replace(
    _HE, burstiness=True, tfidf_weight=0.1
)  # the ranking before inter-image burstiness
#: name → (description, scoring options, expand)
VARIANTS = {
    "tfidf": ("tf-idf alone (`--ranking tfidf`)", replace(_HE, hamming=False), False),
    "he": ("Hamming embedding (HE) alone", _HE, False),
    "he+intra": ("HE + intra-image burstiness", replace(_HE, burstiness=True), False),
    "he+inter": ("HE + inter-image burstiness", replace(_HE, inter_burstiness=True), False),
    "he+intra+inter": (
        "HE + both burstiness terms",
        replace(_HE, burstiness=True, inter_burstiness=True),
        False,
    ),
    "he+intra+tfidf": (
        "HE + intra-image burstiness + 0.1 × tf-idf (the ranking before inter-image burstiness)",
        _BEFORE,
        False,
    ),
    "default": (
        "HE + both burstiness terms + 0.1 × tf-idf (the default ranking)",
        ScoringOptions(),
        False,
    ),
    "default+ma2": (
        "the default + multiple assignment to 2 leaves",
        replace(ScoringOptions(), multiple_assignment=2),
        False,
    ),
    "he+intra+tfidf+expand": (
        "the ranking before inter-image burstiness + query expansion",
        _BEFORE,
        True,
    ),
    "default+expand": ("the default + query expansion", ScoringOptions(), True),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("workdir", type=Path)
    parser.add_argument("benchmarks", type=Path, nargs="+")
    parser.add_argument("--index", help="the index (default: WORKDIR/index.sqlite)")
    parser.add_argument("--verify", choices=("ransac", "hough"), default="ransac")
    parser.add_argument(
        "--variants", default=",".join(VARIANTS), help="comma-separated, of: " + ", ".join(VARIANTS)
    )
    parser.add_argument(
        "--bow-only", default="", help="variants whose verified figures are skipped"
    )
    parser.add_argument("--json", type=Path, help="write the figures here")
    args = parser.parse_args(argv)
    names = [n for n in args.variants.split(",") if n]
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        parser.error(f"unknown variants: {', '.join(unknown)}")
    bow_only = {n for n in args.bow_only.split(",") if n}
    benchmarks = [load_benchmark(p) for p in args.benchmarks]
    location = args.index or args.workdir / "index.sqlite"
    if args.index is None and not Path(location).exists():
        parser.error(
            f"{location} does not exist: run `viewfinder eval … --workdir {args.workdir}` first"
        )
    results = {}
    with VisualIndex.open(location) as index:
        features = query_features(
            benchmarks, args.workdir, index.settings.indexing, 2, progress=False
        )
        length = max(index.store.count_images(), 1)
        for name in names:
            _, scoring, expand = VARIANTS[name]
            verify = VerifyMode.NONE if name in bow_only else VerifyMode(args.verify)
            options = SearchOptions(
                top_k=RANKING_LENGTH, verify=verify, scoring=scoring, expand=expand
            )
            start = time.perf_counter()
            outcomes = run_queries(
                benchmarks, index, features, options, progress=False, ranking_length=length
            )
            figures = benchmark_figures(benchmarks, outcomes, cut=RANKING_LENGTH)
            if name in bow_only:
                for entry in figures.values():
                    entry["verified"] = None
            results[name] = figures
            print(f"{name}: {time.perf_counter() - start:.0f} s", file=sys.stderr, flush=True)
    print(format_markdown(results, benchmarks))
    if args.json:
        args.json.write_text(json.dumps(results, indent=2, default=float))
    return 0


def _cell(entry: dict | None, key: str) -> str:
    if entry is None or entry.get(key) is None:
        return "—"
    return f"{entry[key]:.3f}"


def format_markdown(results: dict[str, dict], benchmarks: list) -> str:
    """One row per variant: per benchmark, its headline metric (N-S for UKBench-style sets,
    else mAP) by bag of words and verified, and mAP on rankings cut at 100."""
    header = ["variant"]
    for b in benchmarks:
        header += [f"{b.name} bow", f"{b.name} verified"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name, figures in results.items():
        row = [VARIANTS[name][0]]
        for b in benchmarks:
            entry = figures[b.name]
            for mode in ("bow", "verified"):
                e = entry[mode]
                if e is not None and e.get("ns_score") is not None:
                    row.append(f"N-S {e['ns_score']:.3f}, mAP {_cell(e, 'mAP')}")
                else:
                    row.append(
                        f"mAP {_cell(e, 'mAP')} (@100 {_cell(e, 'mAP_at_100')})"
                        + (f", P@1 {_cell(e, 'precision_at_1')}" if e is not None else "")
                    )
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
