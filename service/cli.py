"""The `viewfinder` command line."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from indexer import cli as indexer_cli
from indexer.decode import ImageDecodeError
from service.scoring import ScoringOptions
from service.search import MATCHING_MODES, VERIFY_MODES, SearchOptions, Searcher
from storage.index_store import IndexStore, IndexStoreError

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Viewfinder: find the images of a collection that show the same object as a photo.")
indexer_cli.register(app)
bench_app = typer.Typer(no_args_is_help=True, help="Speed benchmarks.")
app.add_typer(bench_app, name="bench")

_S = SearchOptions()


def _verify_mode(value: str) -> str:
    if value not in VERIFY_MODES:
        raise typer.BadParameter(f"must be one of {', '.join(VERIFY_MODES)}")
    return value


def _matching(value: str) -> str:
    if value not in MATCHING_MODES:
        raise typer.BadParameter(f"must be one of {', '.join(MATCHING_MODES)}")
    return value


MatchingOption = typer.Option(_S.matching, callback=_matching,
                              help="Tentative matches: descriptors (codes in the index) or words.")


def _norm(value: str) -> str:
    if value not in ("l1", "l2"):
        raise typer.BadParameter("must be l1 or l2")
    return value


def _roi(value: Optional[str]) -> Optional[tuple[float, float, float, float]]:
    if value is None:
        return None
    try:
        x0, y0, x1, y1 = (float(v) for v in value.split(","))
    except ValueError as exc:
        raise typer.BadParameter("expected x0,y0,x1,y1") from exc
    if not (x1 > x0 and y1 > y0):
        raise typer.BadParameter("expected x0 < x1 and y0 < y1")
    return (x0, y0, x1, y1)


@app.command()
def query(
    image: Path = typer.Argument(..., help="Query photo."),
    index: str = typer.Option(..., "--index", "-i", help="Index file (SQLite) or SQLAlchemy URL."),
    top_k: int = typer.Option(_S.top_k, help="Hits to print."),
    verify: str = typer.Option(_S.verify, callback=_verify_mode, help="none, ransac or hough."),
    shortlist: int = typer.Option(_S.shortlist, help="Candidates verified."),
    min_inliers: int = typer.Option(_S.min_inliers, help="Inliers needed for a verified hit."),
    matching: str = MatchingOption,
    norm: str = typer.Option(_S.scoring.norm, callback=_norm, help="Bag-of-words norm: l1 or l2."),
    roi: Optional[str] = typer.Option(None, callback=_roi, help="Region x0,y0,x1,y1 (query pixels)."),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON."),
) -> None:
    """Search the index with IMAGE and print the hits."""
    try:
        searcher = Searcher(IndexStore(index, create=False))
        data = image.read_bytes()
        result = searcher.search(data, SearchOptions(top_k=top_k, verify=verify, shortlist=shortlist,
                                                     min_inliers=min_inliers, matching=matching,
                                                     scoring=ScoringOptions(norm=norm)), roi)
    except (IndexStoreError, ImageDecodeError, OSError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc
    if as_json:
        typer.echo(json.dumps({"results": [
            {"image_id": h.image_id, "score": h.score, "bow_score": h.bow_score, "num_inliers": h.num_inliers,
             "transform": h.query_from_db.tolist() if h.query_from_db is not None else None,
             "polygon": h.polygon.tolist() if h.polygon is not None else None} for h in result.hits],
            "timing_ms": result.timing_ms}, indent=2))
        return
    typer.echo(f"{result.num_query_features} query features; "
               + ", ".join(f"{k} {v:.1f} ms" for k, v in result.timing_ms.items()))
    for rank, h in enumerate(result.hits, start=1):
        polygon = (" outline " + " ".join(f"({x:.0f},{y:.0f})" for x, y in h.polygon)) if h.polygon is not None else ""
        typer.echo(f"{rank:3d}  {h.score:9.4f}  bow {h.bow_score:.4f}  inliers {h.num_inliers:4d}  {h.image_id}{polygon}")


@app.command(name="eval")
def eval_command(
    benchmarks: list[Path] = typer.Argument(..., help="benchmark.json files (or their folders)."),
    workdir: Path = typer.Option(..., "--workdir", help="Folder for the index and cached query features."),
    verify: str = typer.Option(_S.verify, callback=_verify_mode, help="none, ransac or hough."),
    shortlist: int = typer.Option(_S.shortlist, help="Candidates verified per query."),
    min_inliers: int = typer.Option(_S.min_inliers, help="Inliers needed for a verified hit."),
    matching: str = MatchingOption,
    norm: str = typer.Option(_S.scoring.norm, callback=_norm, help="Bag-of-words norm: l1 or l2."),
    report: Optional[Path] = typer.Option(None, help="Write the JSON report here."),
    rankings: Optional[Path] = typer.Option(None, help="Write the verified rankings (TSV) here."),
    plot: Optional[Path] = typer.Option(None, help="Draw precision-recall curves (PNG) here."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars."),
) -> None:
    """Measure retrieval quality and speed on benchmarks (see the README for the metrics)."""
    from service.benchmark import BenchmarkFormatError
    from service.evaluation import EvaluationOptions, evaluate, write_report

    options = EvaluationOptions(search=SearchOptions(top_k=100, verify=verify, shortlist=shortlist,
                                                     min_inliers=min_inliers, matching=matching,
                                                     scoring=ScoringOptions(norm=norm)))
    try:
        result = evaluate(benchmarks, workdir, options, rankings, plot, progress=not quiet)
    except (BenchmarkFormatError, IndexStoreError, ValueError, OSError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc
    if report:
        write_report(result, report)
    typer.echo(json.dumps(result, indent=2, default=float))


@bench_app.command("ranking")
def bench_ranking(
    num_images: int = typer.Option(100_000, help="Synthetic images in the index."),
    words_per_image: int = typer.Option(1000, help="Visual words per image."),
    num_words: int = typer.Option(0, help="Vocabulary size (0 = the default tree's k**L)."),
    num_queries: int = typer.Option(200, help="Queries timed."),
    zipf: float = typer.Option(1.0, help="Zipf exponent of word frequencies."),
    code_dims: int = typer.Option(32, min=0, max=128, help="Descriptor-code bytes per feature stored (0 = none)."),
    workdir: Optional[Path] = typer.Option(None, help="Where to put the index (default: a temporary folder)."),
    seed: int = typer.Option(0),
) -> None:
    """Ranking latency and index size on a synthetic index; prints a JSON line last."""
    from service.ranking_benchmark import RankingBenchmarkOptions, run_ranking_benchmark

    options = RankingBenchmarkOptions(num_images=num_images, words_per_image=words_per_image,
                                      num_words=num_words, num_queries=num_queries, zipf=zipf,
                                      code_dims=code_dims, seed=seed)
    result = run_ranking_benchmark(options, workdir, progress=True)
    typer.echo(json.dumps(result))

from service import serve_cli  # noqa: E402
serve_cli.register(app)
