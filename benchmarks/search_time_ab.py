#!/usr/bin/env python3
"""Per-query time after extraction of the default search against the earlier one, in one
process, on the same queries, interleaved (each query runs under both settings, in
alternating order), so that a busy machine slows both alike.

Usage:
    python benchmarks/search_time_ab.py WORKDIR BENCHMARK [BENCHMARK ...] [--index LOCATION]
        [--queries N] [--verify ransac|hough] [--top-k 10] [--shortlist 100] [--expand]
        [--against earlier|chamfer-off|votes-before|first-stage-before|one-leaf|numpy|same|
                   full-sampling|sampling-before|chunks-32|chunks-64|one-chunk|gate-off|
                   threads]
        [--extract] [--postings memory|database] [--earlier-postings memory|database]

WORKDIR holds the cached query features of `viewfinder eval` or `viewfinder bench scale`
(and the index, unless `--index`); features cached without their grey image are extracted
again, with it. "earlier" is the search before inter-image burstiness, the posting cap and
the affine fallback of `ransac` (`EARLIER`), or with `--against chamfer-off` the default
search without edge verification; "default" is `SearchOptions()` (with query expansion,
`--expand`). `--against votes-before` times it against the vote verifying every candidate
of the first 100 and those past them with 6 votes (`VOTES_BEFORE`), `first-stage-before`
against the ranking before weak geometric consistency, database-side burstiness and
hubness, verifying the first 100 (`FIRST_STAGE_BEFORE`), `one-leaf` against the default
before multiple assignment (`ONE_LEAF`: each query descriptor in its own leaf, 8 votes past
the head), `numpy` against the default with the compiled kernels off (Hamming scoring and
descriptor matching by numpy alone: the `VIEWFINDER_KERNEL=numpy` of `hamming_kernel`, set
while that setting runs), `same` against the default itself (with `--earlier-postings`),
`full-sampling` against the default before the short sampling of a small pose bin and the
short fit on it (`FULL_SAMPLING`), `sampling-before` against that one with the fallback over
the first 1 000 (`SAMPLING_BEFORE`), `chunks-32`, `chunks-64` and `one-chunk` against the
default verifying in chunks of 32 or 64 candidates or in one (`CHUNKS_32`, `CHUNKS_64`,
`ONE_CHUNK`), `gate-off` against the default without the short fit on a small pose
bin before the fits on every match (`GATE_OFF`), and `threads` against the default verified
by one thread per core (through a second connection, `verify_threads=0`) instead of the
query's own. Prints one JSON line: p50 and p95 (ms) of the stages after extraction
(`AFTER_EXTRACTION`: quantise + rank + preverify + verify + chamfer + expand) per setting,
their ratio, the p50 of each stage, and the peak RSS. With `--extract`, each
query's image is also decoded and its features extracted again, timed, and each setting's
sum of stage p50s after extraction (`expand` aside) is given over the extraction p50
(`over_extraction`). Both settings rank from the inverted file held in memory, and verify
from the keypoints and codes held beside it, as the server does by default (`--postings
database`: read from the index at every search; `--earlier-postings` sets it for the
setting timed against alone, which then searches through a second connection to the
index).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import resource
import sys
import time
from contextlib import ExitStack
from dataclasses import replace
from pathlib import Path

import numpy as np

from viewfinder.service.evaluation.benchmark import load_benchmark
from viewfinder.service.evaluation.evaluate import query_features
from viewfinder.service.search.hamming_kernel import KERNEL_VARIABLE
from viewfinder.service.search.preverify import PreverifyOptions
from viewfinder.service.search.query import AFTER_EXTRACTION, SearchOptions
from viewfinder.service.search.verification import VerifyMode
from viewfinder.service.search.visual_index import VisualIndex

_S = SearchOptions()
#: The defaults before inter-image burstiness, the posting cap and the affine fallback.
EARLIER = replace(
    _S,
    scoring=replace(_S.scoring, inter_burstiness=False, max_postings=0),
    verification=replace(
        _S.verification, ransac=replace(_S.verification.ransac, affine_fallback=False)
    ),
)

#: The vote verifying every candidate of the first 100, and those past them with 6 votes.
VOTES_BEFORE = replace(_S, preverify=replace(_S.preverify, head_votes=0, min_votes=6))
#: The ranking before weak geometric consistency, database-side burstiness and hubness,
#: and no vote: the first 100 verified.
FIRST_STAGE_BEFORE = replace(
    _S,
    scoring=replace(
        _S.scoring,
        weak_geometry=False,
        database_burstiness="none",
        tfidf_weight=0.1,
        hubness=False,
    ),
    preverify=PreverifyOptions(candidates=0, fallback=0),
)
#: The default before multiple assignment: each query descriptor in its own leaf only, and
#: 8 votes past the head.
ONE_LEAF = replace(
    _S,
    scoring=replace(_S.scoring, multiple_assignment=1),
    preverify=replace(_S.preverify, min_votes=8),
)
#: The default without the short fit on a small pose bin before the fits on every match.
GATE_OFF = replace(
    _S,
    verification=replace(_S.verification, ransac=replace(_S.verification.ransac, gate_bin=0)),
)
#: The default before the short sampling of candidates with a small pose bin (and the
#: short fit on it): up to 10 000 RANSAC iterations for every candidate.
FULL_SAMPLING = replace(
    _S,
    verification=replace(
        _S.verification, ransac=replace(_S.verification.ransac, small_bin=0, gate_bin=0)
    ),
)
#: The default before the short sampling of small pose bins (and the short fit on them)
#: and the fallback over the first 2 000: up to 10 000 RANSAC iterations for every
#: candidate, the fallback over the first 1 000.
SAMPLING_BEFORE = replace(FULL_SAMPLING, preverify=replace(_S.preverify, fallback=1000))
#: The default verifying in chunks of 32 and 64 candidates, and in one chunk (every match
#: formed before the first fit).
CHUNKS_32 = replace(_S, verification=replace(_S.verification, chunk=32))
CHUNKS_64 = replace(_S, verification=replace(_S.verification, chunk=64))
ONE_CHUNK = replace(_S, verification=replace(_S.verification, chunk=100_000))
#: What `--against` can name, besides "chamfer-off" (the default without edges).
AGAINST = {
    "earlier": EARLIER,
    "votes-before": VOTES_BEFORE,
    "first-stage-before": FIRST_STAGE_BEFORE,
    "one-leaf": ONE_LEAF,
    "full-sampling": FULL_SAMPLING,
    "sampling-before": SAMPLING_BEFORE,
    "chunks-32": CHUNKS_32,
    "chunks-64": CHUNKS_64,
    "one-chunk": ONE_CHUNK,
    "gate-off": GATE_OFF,
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("workdir", type=Path)
    parser.add_argument("benchmarks", type=Path, nargs="+")
    parser.add_argument("--index")
    parser.add_argument(
        "--queries", type=int, default=0, help="a seeded sample of this many queries (0 = all)"
    )
    parser.add_argument("--verify", choices=("ransac", "hough"), default="ransac")
    parser.add_argument("--top-k", type=int, default=_S.top_k)
    parser.add_argument("--shortlist", type=int, default=_S.shortlist)
    parser.add_argument(
        "--expand", action="store_true", help="the default setting with query expansion"
    )
    parser.add_argument(
        "--against",
        choices=(*AGAINST, "chamfer-off", "numpy", "same", "threads"),
        default="earlier",
        help="what the default is timed against (see the module docstring)",
    )
    parser.add_argument(
        "--extract", action="store_true", help="time each query's decoding and extraction too"
    )
    parser.add_argument(
        "--postings",
        choices=("memory", "database"),
        default="memory",
        help="where the rankings read their postings (the server's default: memory)",
    )
    parser.add_argument(
        "--earlier-postings",
        choices=("memory", "database"),
        help="where the setting timed against reads them (default: as --postings)",
    )
    args = parser.parse_args(argv)
    benchmarks = [load_benchmark(p) for p in args.benchmarks]
    default = replace(_S, expand=args.expand)
    if args.against == "chamfer-off":
        earlier = replace(default, chamfer="off")
    elif args.against in ("numpy", "same", "threads"):  # the same options, run another way
        earlier = default
    elif args.against == "earlier":  # as it ran: without query expansion
        earlier = EARLIER
    else:
        earlier = replace(AGAINST[args.against], expand=args.expand)
    settings = {
        name: replace(
            options, verify=VerifyMode(args.verify), top_k=args.top_k, shortlist=args.shortlist
        )
        for name, options in (("earlier", earlier), ("default", default))
    }
    location = args.index or args.workdir / "index.sqlite"
    earlier_postings = args.earlier_postings or args.postings
    with ExitStack() as stack:
        index = stack.enter_context(
            VisualIndex.open(location, resident_postings=args.postings == "memory")
        )
        index.warm()  # the inverted file loaded before the first timed query
        other = index  # a second connection where the postings or the threads differ
        if earlier_postings != args.postings or args.against == "threads":
            threads = 0 if args.against == "threads" else 1  # 0: one per core
            other = stack.enter_context(
                VisualIndex.open(
                    location, resident_postings=earlier_postings == "memory", verify_threads=threads
                )
            )
            other.warm()
        searched = {"default": index, "earlier": other}
        features = query_features(
            benchmarks, args.workdir, index.settings.indexing, 2, False, _S.grey_side
        )
        queries = [
            (b.qualify(q.image), q.roi, b.image_path(q.image))
            for b in benchmarks
            for q in b.queries
        ]
        if args.queries:
            queries = random.Random(0).sample(queries, min(args.queries, len(queries)))
        times: dict[str, list[float]] = {name: [] for name in settings}
        checked: dict[str, list[float]] = {name: [] for name in settings}  # chamfer ran
        stages: dict[str, dict[str, list[float]]] = {
            name: {stage: [] for stage in AFTER_EXTRACTION} for name in settings
        }
        extraction: list[float] = []
        for i, (name, roi, path) in enumerate(queries):
            if args.extract:
                data = path.read_bytes()
                start = time.perf_counter()
                index.extract(data)
                extraction.append((time.perf_counter() - start) * 1e3)
            order = list(settings) if i % 2 == 0 else list(reversed(settings))
            for setting in order:
                kernel = os.environ.get(KERNEL_VARIABLE)
                if args.against == "numpy" and setting == "earlier":
                    os.environ[KERNEL_VARIABLE] = "numpy"
                try:
                    result = searched[setting].search_features(
                        features[name][0], settings[setting], roi
                    )
                finally:
                    if kernel is None:
                        os.environ.pop(KERNEL_VARIABLE, None)
                    else:
                        os.environ[KERNEL_VARIABLE] = kernel
                times[setting].append(
                    sum(result.timing_ms.get(stage, 0.0) for stage in AFTER_EXTRACTION)
                )
                for stage in AFTER_EXTRACTION:
                    stages[setting][stage].append(result.timing_ms.get(stage, 0.0))
                if "chamfer" in result.timing_ms:
                    checked[setting].append(result.timing_ms["chamfer"])
    figures = {
        name: {
            "p50": round(float(np.percentile(t, 50)), 1),
            "p95": round(float(np.percentile(t, 95)), 1),
        }
        for name, t in times.items()
    }
    per_stage = {
        name: {stage: round(float(np.percentile(t, 50)), 1) for stage, t in by_stage.items()}
        for name, by_stage in stages.items()
    }
    over = {}
    if extraction:
        extract_p50 = float(np.percentile(extraction, 50))
        over = {
            "extraction_p50_ms": round(extract_p50, 1),
            "over_extraction": {
                name: round(
                    sum(p for stage, p in by_stage.items() if stage != "expand") / extract_p50, 3
                )
                for name, by_stage in per_stage.items()
            },
        }
    print(
        json.dumps(
            {
                "queries": len(queries),
                "expand": args.expand,
                "against": args.against,
                "after_extraction_ms": figures,
                "stage_p50_ms": per_stage,
                "chamfer_ran": {
                    name: {
                        "queries": len(t),
                        "p50": round(float(np.percentile(t, 50)), 1) if t else None,
                        "p95": round(float(np.percentile(t, 95)), 1) if t else None,
                    }
                    for name, t in checked.items()
                },
                "ratio_p50": round(figures["default"]["p50"] / figures["earlier"]["p50"], 3),
                "ratio_p95": round(figures["default"]["p95"] / figures["earlier"]["p95"], 3),
                **over,
                "postings": {"default": args.postings, "earlier": earlier_postings},
                "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
