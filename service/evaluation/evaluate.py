"""The evaluation job: index the union of benchmarks' databases, run every query, report.

Image names are qualified as `<benchmark folder>/<path>` so several benchmarks share one
index, each database acting as distractors for the others' queries. Query features are
cached in the work folder so that evaluating another verification mode costs only the
search.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from viewfinder.indexer.build import BuildOptions, extract_many
from viewfinder.indexer.features import Features
from viewfinder.indexer.image_files import load_features, save_features
from viewfinder.indexer.indexing import IndexingOptions
from viewfinder.indexer.progress import progress_bar
from viewfinder.indexer.vocabulary import VocabularyTree
from viewfinder.service.evaluation.benchmark import Benchmark, load_benchmark
from viewfinder.service.evaluation.metrics import (
    NS_SCORE_DEPTH,
    average_precision,
    corner_error,
    mean_interpolated_curve,
    precision_recall_curve,
    summarise,
    summarise_homographies,
)
from viewfinder.service.evaluation.pr_plot import PrCurve, plot_curves
from viewfinder.service.search.index_location import AnyIndex, create_index
from viewfinder.service.search.query import OPTIONAL_STAGES, STAGES, SearchOptions
from viewfinder.service.search.scoring import Norm
from viewfinder.service.search.verification import VerifyMode

#: Length of the rankings of `viewfinder bench scale` and of `eval --ranking-length`'s
#: earlier default; `eval` now ranks the whole collection and also reports its metrics
#: on the rankings cut at this length (`mAP_at_100`).
RANKING_LENGTH = 100


@dataclass(frozen=True)
class EvaluationOptions:
    """Settings of an evaluation run."""

    # Verification mode, shortlist…; query expansion is on: an evaluation ranks far more
    # than a search shows, and expansion is what finds the rest of a long relevant list.
    search: SearchOptions = SearchOptions(top_k=RANKING_LENGTH, expand=True)
    build: BuildOptions = BuildOptions()  # how the index is built when missing
    # Images ranked per query; None ranks the whole collection (the Oxford/Paris protocol):
    # the verified hits first by inliers, then every other image with a positive
    # bag-of-words score by that score.
    ranking_length: int | None = None

    def __post_init__(self) -> None:
        if self.ranking_length is not None and self.ranking_length < 1:
            raise ValueError(f"ranking_length must be at least 1, got {self.ranking_length}")


MODES = ("bow", "verified")
#: Verified hits per query whose matches an outcome keeps when asked (`run_queries`): what
#: the HTML report draws, the best hit besides the query's own image (first, when a
#: benchmark indexes its queries).
MATCHES_KEPT = 2


@dataclass(frozen=True)
class HitMatches:
    """A verified hit's inlier matches, `(M, 4) float64` rows `[query_x, query_y, db_x,
    db_y]` (`Hit.matches`), and its image's `(width, height)` px, their database frame."""

    matches: np.ndarray
    size: tuple[int, int]


@dataclass
class QueryOutcome:
    """The answer to one benchmark query, in both modes."""

    name: str  # qualified query name
    bow: list[str]  # ranking before verification, qualified image names
    verified: list[str]
    scores: list[float]  # verified ranking scores
    transforms: dict[str, np.ndarray]  # qualified image name → query_from_db (3, 3) float64
    timing_ms: dict[str, float]
    polygons: dict[str, np.ndarray] = field(
        default_factory=dict
    )  # image → (4, 2) float64 outline, query px
    query_size: tuple[int, int] = (0, 0)  # (width, height) of the query in the pixels of `polygons`
    # The first `MATCHES_KEPT` verified hits' matches, by image (only when asked).
    matches: dict[str, HitMatches] = field(default_factory=dict)
    # What verified each verified hit (`Hit.verified_by`), by image.
    verified_by: dict[str, str] = field(default_factory=dict)


def _cache_path(workdir: Path, name: str) -> Path:
    return workdir / "query-features" / (name.replace("#", "_") + ".npz")


def query_features(
    benchmarks: list[Benchmark],
    workdir: Path,
    indexing: IndexingOptions,
    workers: int,
    progress: bool,
    grey_side: int = 0,
) -> dict[str, tuple[Features, float]]:
    """Features (and extraction seconds) of every distinct query image, extracted with the
    index's settings `indexing` and cached on disk; with `grey_side`, each keeps its grey
    image at that side (`Features.grey`, for edge verification), and a cached one without
    it, or of another side, is extracted again."""
    wanted: dict[str, Path] = {}
    for b in benchmarks:
        for q in b.queries:
            wanted[b.qualify(q.image)] = b.image_path(q.image)
    out: dict[str, tuple[Features, float]] = {}
    missing = []
    for name in wanted:
        cache = _cache_path(workdir, name)
        if cache.exists():
            features, extra = load_features(cache)
            if not grey_side or extra.get("grey_side") == grey_side:
                out[name] = (features, extra["seconds"])
                continue
        missing.append(name)
    results = extract_many(
        [wanted[n] for n in missing], indexing, workers, progress, "query features", grey_side
    )
    # strict: after the last name, zip asks `results` for one more, which lets the bar and the
    # worker pool finish (a plain zip stops at `missing` and leaves the generator suspended).
    for name, (features, seconds) in zip(missing, results, strict=True):
        if isinstance(features, str):
            raise ValueError(f"query {name} cannot be read: {features}")
        extra = {"grey_side": grey_side} if grey_side else {}
        save_features(_cache_path(workdir, name), features, seconds=seconds, **extra)
        out[name] = (features, seconds)
    return out


def run_queries(
    benchmarks: list[Benchmark],
    index: AnyIndex,
    features: dict[str, tuple[Features, float]],
    options: SearchOptions,
    progress: bool,
    ranking_length: int = RANKING_LENGTH,
    keep_matches: bool = False,
) -> dict[str, list[QueryOutcome]]:
    """Every query of every benchmark, searched without and with verification, each ranking
    `ranking_length` images: `name → outcomes` in query order; with `keep_matches`, each
    keeps the matches of its first `MATCHES_KEPT` verified hits."""
    bow_options = replace(options, verify=VerifyMode.NONE, top_k=ranking_length)
    verified_options = replace(options, top_k=ranking_length, return_matches=keep_matches)
    out: dict[str, list[QueryOutcome]] = {}
    total = sum(len(b.queries) for b in benchmarks)
    bar = progress_bar(
        total=total, desc=f"queries ({options.verify.value})", unit="q", enabled=progress
    )
    for b in benchmarks:
        rows = []
        for i, q in enumerate(b.queries):
            feats, seconds = features[b.qualify(q.image)]
            bow = index.search_features(feats, bow_options, q.roi)
            ver = index.search_features(feats, verified_options, q.roi, extract_ms=seconds * 1e3)
            rows.append(
                QueryOutcome(
                    name=b.query_name(i),
                    bow=[h.image_id for h in bow.hits],
                    verified=[h.image_id for h in ver.hits],
                    scores=[h.score for h in ver.hits],
                    transforms={
                        h.image_id: h.query_from_db for h in ver.hits if h.query_from_db is not None
                    },
                    timing_ms=ver.timing_ms,
                    polygons={h.image_id: h.polygon for h in ver.hits if h.polygon is not None},
                    query_size=(ver.query_width, ver.query_height),
                    matches={
                        h.image_id: HitMatches(h.matches, (h.width, h.height))
                        for h in [h for h in ver.hits if h.matches is not None][:MATCHES_KEPT]
                    },
                    verified_by={h.image_id: h.verified_by for h in ver.hits if h.verified_by},
                )
            )
            bar.update(1)
        out[b.name] = rows
    bar.close()
    return out


def homography_errors(benchmark: Benchmark, outcomes: list[QueryOutcome]) -> list[float]:
    """Corner error of each ground-truth pair, from the verified hit of `src` in the
    results of the query `dst` (inf when `src` was not verified)."""
    by_image = {
        benchmark.qualify(q.image): o
        for q, o in zip(benchmark.queries, outcomes, strict=True)
        if q.roi is None
    }
    errors = []
    for pair in benchmark.homographies:
        outcome = by_image.get(benchmark.qualify(pair.dst))
        estimate = outcome.transforms.get(benchmark.qualify(pair.src)) if outcome else None
        with Image.open(benchmark.image_path(pair.src)) as im:
            width, height = im.size
        errors.append(corner_error(estimate, pair.H, width, height))
    return errors


def query_average_precisions(
    benchmark: Benchmark, outcomes: list[QueryOutcome], mode: str = "verified"
) -> list[float]:
    """Average precision of each query's ranking in `mode` ("bow" or "verified"), in query order,
    scored as the report's mAP is."""
    out = []
    for q, outcome in zip(benchmark.queries, outcomes, strict=True):
        exclude = (benchmark.qualify(q.image),) if benchmark.queries_in_database else ()
        out.append(
            average_precision(
                getattr(outcome, mode),
                [benchmark.qualify(r) for r in q.relevant],
                [benchmark.qualify(j) for j in q.junk],
                exclude,
            )
        )
    return out


def is_ukbench_style(benchmark: Benchmark) -> bool:
    """Whether the N-S score means something for `benchmark`: as in UKBench, every query is
    itself indexed and forms, with its relevant images, a group of exactly 4."""
    return benchmark.queries_in_database and all(
        len({q.image, *q.relevant}) == NS_SCORE_DEPTH for q in benchmark.queries
    )


def stage_percentiles(rows: list[QueryOutcome]) -> dict[str, dict[str, float]]:
    """p50 and p95 of each stage of the verified searches `rows` (0 for a query it did not
    run in), optional stages when run."""
    stages = [s for s in STAGES if s not in OPTIONAL_STAGES or any(s in o.timing_ms for o in rows)]
    return {stage: percentiles([o.timing_ms.get(stage, 0.0) for o in rows]) for stage in stages}


def chamfer_percentiles(rows: list[QueryOutcome]) -> dict[str, float]:
    """p50 and p95 of the `chamfer` stage over the searches `rows` it ran in (a candidate
    checked by its edges), and their number (`queries`)."""
    ran = [o.timing_ms["chamfer"] for o in rows if "chamfer" in o.timing_ms]
    return {**percentiles(ran), "queries": len(ran)}


def percentiles(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, np.float64)
    return (
        {"p50": float(np.percentile(a, 50)), "p95": float(np.percentile(a, 95))} if a.size else {}
    )


def evaluate(
    benchmark_paths: list[Path],
    workdir: Path,
    options: EvaluationOptions = EvaluationOptions(),
    rankings_path: Path | None = None,
    plot_path: Path | None = None,
    progress: bool = True,
    index_location: str | Path | None = None,
    html_path: Path | None = None,
) -> dict[str, Any]:
    """Run the whole evaluation and return the report (see the README for its keys).

    `plot_path` receives the precision-recall curves, `html_path` a self-contained page of
    the report (`viewfinder.service.evaluation.html_report`).

    The index is `index_location` (a SQLite file or a SQLAlchemy URL, e.g. a PostgreSQL
    database) when given, else `workdir/index.sqlite`; the query features are cached in
    `workdir` either way."""
    benchmarks = [load_benchmark(Path(p)) for p in benchmark_paths]
    names = [b.name for b in benchmarks]
    if len(set(names)) != len(names) or len({b.folder_name for b in benchmarks}) != len(names):
        raise ValueError("benchmarks must have distinct names and folders")
    workdir.mkdir(parents=True, exist_ok=True)
    with create_index(
        index_location if index_location is not None else workdir / "index.sqlite"
    ) as index:
        return _evaluate(
            benchmarks, index, workdir, options, rankings_path, plot_path, progress, html_path
        )


def _evaluate(
    benchmarks: list[Benchmark],
    index: AnyIndex,
    workdir: Path,
    options: EvaluationOptions,
    rankings_path: Path | None,
    plot_path: Path | None,
    progress: bool,
    html_path: Path | None = None,
) -> dict[str, Any]:
    store = index.store
    files = sorted({(b.qualify(p), b.image_path(p)) for b in benchmarks for p in b.database})
    build_summary = index.build(files, options.build, progress)
    if store.count_images() != len(files) or set(store.live_image_ids()) != {f[0] for f in files}:
        raise ValueError("the index holds other images; use a new --workdir (or an empty --index)")
    tree = index.require_tree()
    features = query_features(
        benchmarks,
        workdir,
        index.settings.indexing,
        options.build.workers,
        progress,
        options.search.grey_side,
    )
    length = options.ranking_length or max(store.count_images(), 1)
    queries_start = time.perf_counter()
    outcomes = run_queries(
        benchmarks, index, features, options.search, progress, length, html_path is not None
    )
    query_seconds = time.perf_counter() - queries_start

    report: dict[str, Any] = {
        "benchmarks": benchmark_figures(benchmarks, outcomes, cut=RANKING_LENGTH),
        "settings": search_settings(options.search, tree, options.ranking_length),
    }
    all_rows = [o for rows in outcomes.values() for o in rows]
    report["timing_ms"] = stage_percentiles(all_rows)
    report["chamfer_ms"] = chamfer_percentiles(all_rows)
    size = store.size_bytes()
    report["index"] = {
        "images": store.count_images(),
        "bytes": size,
        "bytes_per_image": (size / max(store.count_images(), 1)) if size else None,
        "built_now": build_summary.indexed,
        "failed": build_summary.failed,
        "backend": store.backend,
        "build_seconds": round(build_summary.seconds, 3),
        "query_seconds": round(query_seconds, 3),
    }
    if rankings_path:
        write_rankings(rankings_path, all_rows)
    if plot_path or html_path:
        curves = benchmark_curves(benchmarks, outcomes, report["benchmarks"])
    if plot_path:
        plot_curves(curves, plot_path)
    if html_path:
        from viewfinder.service.evaluation.html_report import (
            write_html_report,
        )  # Pillow drawing, only when asked

        write_html_report(html_path, report, benchmarks, outcomes, curves, store.thumbnail)
    return report


def benchmark_curves(
    benchmarks: list[Benchmark], outcomes: dict[str, list[QueryOutcome]], figures: dict[str, Any]
) -> list[PrCurve]:
    """The mean precision-recall curve of each benchmark in each mode, with its mAP from
    `figures` (the report's `benchmarks`)."""
    curves = []
    for b in benchmarks:
        for mode in MODES:
            precision, recall = _mean_curve(b, [getattr(o, mode) for o in outcomes[b.name]])
            curves.append(PrCurve(b.name, mode, precision, recall, figures[b.name][mode]["mAP"]))
    return curves


def search_settings(
    options: SearchOptions, tree: VocabularyTree, ranking_length: int | None = RANKING_LENGTH
) -> dict[str, Any]:
    """The `settings` of a report: how the queries were answered (`ranking_length` None:
    the whole collection, reported as "all")."""
    return {
        "verify": options.verify.value,
        "shortlist": options.shortlist,
        "min_inliers": options.min_inliers,
        "norm": options.scoring.norm.value,
        # Hamming embedding as asked for and as the tree allows (postings may still lack
        # signatures: an index built before it ranks by tf-idf).
        "hamming": bool(
            options.scoring.hamming and tree.hamming is not None and options.scoring.norm is Norm.L2
        ),
        "hamming_threshold": options.scoring.hamming_threshold,
        "burstiness": options.scoring.burstiness,
        "inter_burstiness": options.scoring.inter_burstiness,
        "tfidf_weight": options.scoring.tfidf_weight,
        "multiple_assignment": options.scoring.multiple_assignment,
        "max_postings": options.scoring.max_postings,
        "matching": options.matching.value if tree.code is not None else "words",
        "expand": options.expand,
        "expansion_hits": options.expansion.hits,
        "chamfer": options.chamfer.value,
        "vocabulary_words": tree.num_words,
        "ranking_length": "all" if ranking_length is None else ranking_length,
    }


def benchmark_figures(
    benchmarks: list[Benchmark], outcomes: dict[str, list[QueryOutcome]], cut: int | None = None
) -> dict[str, Any]:
    """`name → {bow, verified} → metrics` of a report (see the README for the metrics); with
    `cut`, also `mAP_at_<cut>`, the mAP of the rankings cut at `cut` images."""
    out: dict[str, Any] = {}
    for b in benchmarks:
        rows = outcomes[b.name]
        entry = {}
        for stage in MODES:
            summary = summarise(b, [getattr(o, stage) for o in rows], qualified=True)
            if cut is not None:
                summary[f"mAP_at_{cut}"] = summarise(
                    b, [getattr(o, stage)[:cut] for o in rows], qualified=True
                )["mAP"]
            if not is_ukbench_style(b):
                summary["ns_score"] = (
                    None  # a count in the top 4 means nothing for other group sizes
                )
            if stage == "verified":
                summary.update(verified_counts(b, rows))
            if b.homographies:
                summary.update(
                    summarise_homographies(homography_errors(b, rows))
                    if stage == "verified"
                    else {"homography_within_5px": None, "mean_corner_error_px": None}
                )
            else:
                summary.update({"homography_within_5px": None})
            entry[stage] = summary
        out[b.name] = entry
    return out


def verified_counts(benchmark: Benchmark, outcomes: list[QueryOutcome]) -> dict[str, int]:
    """Over a benchmark's queries: the verified hits (`verified_hits`), those neither
    relevant nor junk nor the query itself (`verified_non_relevant`), and those verified by
    their edges alone (`verified_by_edges`, `Hit.verified_by`)."""
    hits = wrong = by_edges = 0
    for q, outcome in zip(benchmark.queries, outcomes, strict=True):
        right = {benchmark.qualify(i) for i in (q.image, *q.relevant, *q.junk)}
        hits += len(outcome.transforms)
        wrong += sum(1 for image in outcome.transforms if image not in right)
        by_edges += sum(1 for how in outcome.verified_by.values() if how == "edges")
    return {"verified_hits": hits, "verified_non_relevant": wrong, "verified_by_edges": by_edges}


def _mean_curve(b: Benchmark, rankings: list[list[str]]) -> tuple[np.ndarray, np.ndarray]:
    per_query = []
    for q, ranking in zip(b.queries, rankings, strict=True):
        exclude = (b.qualify(q.image),) if b.queries_in_database else ()
        per_query.append(
            precision_recall_curve(
                ranking, [b.qualify(r) for r in q.relevant], [b.qualify(j) for j in q.junk], exclude
            )
        )
    return mean_interpolated_curve(per_query)


def write_rankings(path: Path, outcomes: list[QueryOutcome]) -> None:
    """`query<TAB>rank<TAB>image<TAB>score`, rank from 1, the verified ranking."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", encoding="utf-8") as f:
        for o in outcomes:
            for rank, (image, score) in enumerate(zip(o.verified, o.scores, strict=True), start=1):
                f.write(f"{o.name}\t{rank}\t{image}\t{score:.6f}\n")


def write_report(report: dict[str, Any], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=2, default=float))
