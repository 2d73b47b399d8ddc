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
from typing import Any, NamedTuple

from viewfinder.service.evaluation.benchmark import load_benchmark
from viewfinder.service.evaluation.evaluate import (
    RANKING_LENGTH,
    benchmark_figures,
    query_features,
    run_queries,
    stage_percentiles,
)
from viewfinder.service.search.descriptor_matching import DescriptorMatchingOptions
from viewfinder.service.search.preverify import PreverifyOptions
from viewfinder.service.search.query import SearchOptions
from viewfinder.service.search.ransac import RansacOptions
from viewfinder.service.search.scoring import ScoringOptions
from viewfinder.service.search.verification import VerificationOptions, VerifyMode
from viewfinder.service.search.visual_index import VisualIndex
from viewfinder.service.search.weak_geometry import WeakGeometryOptions

#: Hamming embedding with nothing else: the base every variant adds to.
_HE = ScoringOptions(burstiness=False, inter_burstiness=False, tfidf_weight=0.0, hubness=False)
_BEFORE = replace(
    _HE, burstiness=True, tfidf_weight=0.1
)  # the ranking before inter-image burstiness


class Variant(NamedTuple):
    """A ranking to measure: its description, scoring options, query expansion, the
    shortlist length verified, the vote before verification and the fallback of an unsure
    ranking (neither unless given) and the verification options."""

    description: str
    scoring: ScoringOptions
    expand: bool = False
    shortlist: int = SearchOptions().shortlist
    preverify: PreverifyOptions = PreverifyOptions(candidates=0, fallback=0)
    verification: VerificationOptions = VerificationOptions()


#: The ranking before weak geometric consistency and database-side burstiness.
_E = ScoringOptions(weak_geometry=False, database_burstiness="none", tfidf_weight=0.1)
_E_WGC = replace(_E, weak_geometry=True)
_SQRT = replace(_E_WGC, database_burstiness="sqrt")


def _vote(candidates: int, head: int, min_votes: int, fallback: int = 0) -> PreverifyOptions:
    """The vote with every candidate of the head verified, whatever its votes."""
    return PreverifyOptions(candidates, head, min_votes, fallback, head_votes=0)


#: The vote before multiple assignment: 8 votes past the head.
_BEFORE_MA = replace(SearchOptions().preverify, min_votes=8)
#: The fallback over the first 1 000.
_FALLBACK_1000 = replace(SearchOptions().preverify, fallback=1000)
#: Up to 10 000 RANSAC iterations for every candidate, whatever its fullest pose bin, and
#: no short fit on the bin first.
_FULL_SAMPLING = VerificationOptions(ransac=RansacOptions(small_bin=0, gate_bin=0))


def _default(
    description: str,
    preverify: PreverifyOptions = SearchOptions().preverify,
    verification: VerificationOptions = VerificationOptions(),
    **scoring: Any,
) -> Variant:
    """The default search with the `scoring` fields given changed, and the vote and the
    verification options given."""
    return Variant(
        description,
        replace(ScoringOptions(), **scoring),
        preverify=preverify,
        verification=verification,
    )


#: name → Variant
VARIANTS = {
    "tfidf": Variant("tf-idf alone (`--ranking tfidf`)", replace(_HE, hamming=False)),
    "he": Variant("Hamming embedding (HE) alone", _HE),
    "he+intra": Variant("HE + intra-image burstiness", replace(_HE, burstiness=True)),
    "he+inter": Variant("HE + inter-image burstiness", replace(_HE, inter_burstiness=True)),
    "he+intra+inter": Variant(
        "HE + both burstiness terms", replace(_HE, burstiness=True, inter_burstiness=True)
    ),
    "he+intra+tfidf": Variant(
        "HE + intra-image burstiness + 0.1 × tf-idf (the ranking before inter-image burstiness)",
        _BEFORE,
    ),
    "earlier": Variant(
        "HE + both burstiness terms + 0.1 × tf-idf, the first 100 verified (the earlier default)",
        _E,
    ),
    "earlier+ma2": Variant(
        "the earlier default + multiple assignment to 2 leaves", replace(_E, multiple_assignment=2)
    ),
    "earlier+db-sqrt": Variant(
        "the earlier default + database-side burstiness (√k)",
        replace(_E, database_burstiness="sqrt"),
    ),
    "earlier+db-best": Variant(
        "the earlier default + one vote per database feature",
        replace(_E, database_burstiness="best"),
    ),
    "earlier+wgc": Variant("the earlier default + weak geometric consistency (WGC)", _E_WGC),
    "earlier+wgc+db-best": Variant(
        "the earlier default + WGC + one vote per database feature",
        replace(_E_WGC, database_burstiness="best"),
    ),
    "earlier+wgc+db-sqrt": Variant("the earlier default + WGC + database-side burstiness", _SQRT),
    "earlier+wgc+ma2": Variant(
        "the earlier default + WGC + multiple assignment to 2 leaves",
        replace(_E_WGC, multiple_assignment=2),
    ),
    "wgc+db-sqrt+joint": Variant(
        "WGC on the joint (angle, scale) histogram + database-side burstiness",
        replace(_SQRT, geometry=WeakGeometryOptions(joint=True)),
    ),
    "wgc16+db-sqrt": Variant(
        "WGC with 16 angle bins + database-side burstiness",
        replace(_SQRT, geometry=WeakGeometryOptions(angle_bins=16)),
    ),
    "wgc+db-sqrt+h20": Variant(
        "WGC + database-side burstiness, Hamming threshold 20", replace(_SQRT, hamming_threshold=20)
    ),
    "wgc+db-sqrt+h28": Variant(
        "WGC + database-side burstiness, Hamming threshold 28", replace(_SQRT, hamming_threshold=28)
    ),
    "wgc+db-sqrt+tfidf0": Variant(
        "WGC + database-side burstiness, no tf-idf share", replace(_SQRT, tfidf_weight=0.0)
    ),
    "wgc+db-sqrt+tfidf03": Variant(
        "WGC + database-side burstiness, 0.03 × tf-idf (the default ranking)",
        replace(_SQRT, tfidf_weight=0.03),
    ),
    "wgc+db-sqrt+tfidf01+h20": Variant(
        "WGC + database-side burstiness, 0.01 × tf-idf, Hamming threshold 20",
        replace(_SQRT, tfidf_weight=0.01, hamming_threshold=20),
    ),
    "wgc+db-sqrt+joint+tfidf0": Variant(
        "joint WGC + database-side burstiness, no tf-idf share",
        replace(_SQRT, tfidf_weight=0.0, geometry=WeakGeometryOptions(joint=True)),
    ),
    "wgc+db-sqrt+vote500h20m8": Variant(
        "WGC + database-side burstiness; of 500 candidates the first 20 and those with 8 "
        "consistent votes verified",
        _SQRT,
        preverify=_vote(500, 20, 8),
    ),
    "wgc+db-sqrt+tfidf0+vote500h100m5": Variant(
        "WGC + database-side burstiness, no tf-idf share; of 500 candidates the first 100 "
        "and those with 5 consistent votes verified",
        replace(_SQRT, tfidf_weight=0.0),
        preverify=_vote(500, 100, 5),
    ),
    "default+head50": Variant(
        "the default with only the first 50 verified whatever their votes, those past them "
        "with 6 consistent votes",
        ScoringOptions(),
        preverify=_vote(500, 50, 6, 1000),
    ),
    "vote": Variant(
        "WGC + database-side burstiness, 0.03 × tf-idf; of 500 candidates the first 100 and "
        "those with 6 consistent votes verified",
        replace(ScoringOptions(), hubness=False),
        preverify=_vote(500, 100, 6),
    ),
    "default": _default(
        "the same, and when none verifies, the others of the first 2 000 verified (the default)"
    ),
    "default+votes6": _default(
        "the default with every candidate of the first 100 verified, and those past them "
        "with 6 consistent votes",
        preverify=replace(SearchOptions().preverify, head_votes=0, min_votes=6),
    ),
    "default-hubness": _default(
        "the default without hubness damping (the scores as they were before it)",
        hubness=False,
    ),
    "default+fallback500": Variant(
        "the `vote` search with the fallback over the first 500",
        ScoringOptions(),
        preverify=_vote(500, 100, 6, 500),
    ),
    "default+ratio90": _default(
        "the default with Lowe's ratio 0.9 for the descriptor matches (instead of 0.85)",
        verification=VerificationOptions(descriptor_matching=DescriptorMatchingOptions(ratio=0.9)),
    ),
    "default-ma": _default(
        "the default before multiple assignment: each query descriptor in its own leaf only, "
        "8 votes past the first 100",
        preverify=_BEFORE_MA,
        multiple_assignment=1,
    ),
    "default+votes8": _default(
        "the default with 8 votes past the first 100 (instead of 12)", preverify=_BEFORE_MA
    ),
    "default+ma2": _default(
        "the default with multiple assignment to 2 leaves (instead of 3)", multiple_assignment=2
    ),
    "default+ma4": _default(
        "the default with multiple assignment to 4 leaves (instead of 3)", multiple_assignment=4
    ),
    "default+ratio11": _default(
        "the default with multiple assignment within 1.1 times the distance (instead of 1.2)",
        assignment_ratio=1.1,
    ),
    "default+ratio13": _default(
        "the default with multiple assignment within 1.3 times the distance (instead of 1.2)",
        assignment_ratio=1.3,
    ),
    "default+iters1000": _default(
        "the default with at most 1 000 RANSAC iterations (instead of 10 000)",
        verification=VerificationOptions(ransac=RansacOptions(max_iters=1000)),
    ),
    "default-small-bin": _default(
        "the default with up to 10 000 RANSAC iterations for every candidate (also those whose "
        "fullest pose bin holds fewer than 20 matches, sampled at most 1 000 times by default) "
        "and no short fit on the bin first",
        verification=_FULL_SAMPLING,
    ),
    "sampling-before": _default(
        "the default before the short sampling of small pose bins (and the short fit on them) "
        "and the fallback over the first 2 000: up to 10 000 RANSAC iterations for every "
        "candidate, the fallback over the first 1 000",
        preverify=_FALLBACK_1000,
        verification=_FULL_SAMPLING,
    ),
    "default+first50": _default(
        "the default with the first 50 verified with one consistent vote (instead of 100), "
        "those past them with 12",
        preverify=replace(SearchOptions().preverify, head=50),
    ),
    "default+first30": _default(
        "the default with the first 30 verified with one consistent vote (instead of 100), "
        "those past them with 12",
        preverify=replace(SearchOptions().preverify, head=30),
    ),
    "default+cells3": _default(
        "the default with descriptor matching in the cells of level 3 of the tree (instead of "
        "2), each query feature in its own and the next nearest",
        verification=VerificationOptions(
            descriptor_matching=DescriptorMatchingOptions(cell_level=3)
        ),
    ),
    "default+cells3q3": _default(
        "the default with descriptor matching in the cells of level 3 of the tree, each query "
        "feature in its own and the 2 next nearest",
        verification=VerificationOptions(
            descriptor_matching=DescriptorMatchingOptions(cell_level=3, query_cells=3)
        ),
    ),
    "default-gate": _default(
        "the default without the short fit on a pose bin of fewer than 60 matches before the "
        "fits on every match",
        verification=VerificationOptions(ransac=RansacOptions(gate_bin=0)),
    ),
    "default+bin16": _default(
        "the default with RANSAC only for candidates whose fullest pose bin holds 16 matches "
        "(instead of 12)",
        verification=VerificationOptions(prefilter_votes=16),
    ),
    "default+bin20": _default(
        "the default with RANSAC only for candidates whose fullest pose bin holds 20 matches "
        "(instead of 12)",
        verification=VerificationOptions(prefilter_votes=20),
    ),
    "default+fallback1000": _default(
        "the default with the fallback over the first 1 000 (instead of 2 000)",
        preverify=_FALLBACK_1000,
    ),
    "he+intra+tfidf+expand": Variant(
        "the ranking before inter-image burstiness + query expansion", _BEFORE, True
    ),
    "earlier+expand": Variant("the earlier default + query expansion", _E, True),
    "default+expand": Variant(
        "the default + query expansion", ScoringOptions(), True, preverify=SearchOptions().preverify
    ),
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
    parser.add_argument(
        "--ranking-length",
        type=int,
        default=0,
        help="images ranked per query (default 0: the whole collection)",
    )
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
        length = args.ranking_length or max(index.store.count_images(), 1)
        for name in names:
            variant = VARIANTS[name]
            verify = VerifyMode.NONE if name in bow_only else VerifyMode(args.verify)
            options = SearchOptions(
                top_k=RANKING_LENGTH,
                verify=verify,
                scoring=variant.scoring,
                expand=variant.expand,
                shortlist=variant.shortlist,
                preverify=variant.preverify,
                verification=variant.verification,
            )
            start = time.perf_counter()
            outcomes = run_queries(
                benchmarks, index, features, options, progress=False, ranking_length=length
            )
            figures = benchmark_figures(benchmarks, outcomes, cut=RANKING_LENGTH)
            if name in bow_only:
                for entry in figures.values():
                    entry["verified"] = None
            rows = [o for per_benchmark in outcomes.values() for o in per_benchmark]
            figures["timing_ms"] = stage_percentiles(rows)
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
    header = ["variant", "rank p50 ms", "preverify p50 ms", "verify p50 ms"]
    for b in benchmarks:
        header += [f"{b.name} bow", f"{b.name} verified"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name, figures in results.items():
        row = [VARIANTS[name].description]
        timing = figures.get("timing_ms", {})
        stages = ("rank", "preverify", "verify")
        row += [f"{timing.get(s, {}).get('p50', 0.0):.1f}" for s in stages]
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
