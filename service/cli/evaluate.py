"""`viewfinder eval` and `viewfinder bench`: measuring quality and speed."""

from __future__ import annotations

import enum
import json
from dataclasses import replace
from pathlib import Path

import typer

from viewfinder.indexer.vocabulary import KMeansEngine, VocabularyOptions
from viewfinder.service.api.search_params import SearchParams
from viewfinder.service.cli.command import CommandApp
from viewfinder.service.cli.index import VocabularySize
from viewfinder.service.cli.options import QuietOption, reported_errors
from viewfinder.service.cli.query import (
    AssignmentOption,
    ChamferOption,
    MatchingOption,
    MinInliersOption,
    NormOption,
    RankingOption,
    ShortlistOption,
    VerifyOption,
)
from viewfinder.service.evaluation.ranking_benchmark import (
    RankingBenchmarkOptions,
    run_ranking_benchmark,
)
from viewfinder.service.evaluation.scale_benchmark import VocabularyFrom
from viewfinder.service.evaluation.shard_benchmark import ShardBenchmarkOptions
from viewfinder.service.evaluation.word_laws import WordLaw
from viewfinder.service.search.edge_verification import ChamferMode
from viewfinder.service.search.query import MatchingMode, SearchOptions
from viewfinder.service.search.scoring import Norm, RankingMode
from viewfinder.service.search.verification import VerifyMode

_S = SearchOptions()

app = CommandApp()
_R = RankingBenchmarkOptions()
_B = ShardBenchmarkOptions()
bench = CommandApp(help="Speed benchmarks.", no_args_is_help=True)
app.add_typer(bench, name="bench")


class ReportFormat(str, enum.Enum):
    """What `viewfinder eval` prints on stdout."""

    JSON = "json"  # the JSON report (the summary table goes to stderr)
    TABLE = "table"  # the summary table only (the JSON report with --report)


def with_max_postings(options: SearchOptions, max_postings: int) -> SearchOptions:
    """`options` with the ranking's posting cap set to `max_postings`."""
    return replace(options, scoring=replace(options.scoring, max_postings=max_postings))


@bench.callback()
def bench_group() -> None:
    """Speed benchmarks."""


@app.command(name="eval")
def eval_command(
    benchmarks: list[Path] = typer.Argument(..., help="benchmark.json files (or their folders)."),
    workdir: Path = typer.Option(
        ..., "--workdir", help="Folder for the index and cached query features."
    ),
    index: str | None = typer.Option(
        None,
        "--index",
        "-i",
        help="Build and query this index instead of WORKDIR/index.sqlite: a SQLite file or a "
        "SQLAlchemy URL such as postgresql+psycopg://host/db; it must be empty or hold "
        "these benchmarks only.",
    ),
    verify: VerifyMode = VerifyOption,
    shortlist: int = ShortlistOption,
    min_inliers: int = MinInliersOption,
    matching: MatchingMode = MatchingOption,
    norm: Norm = NormOption,
    ranking: RankingMode = RankingOption,
    assignment: int = AssignmentOption,
    expand: bool = typer.Option(
        True,
        "--expand/--no-expand",
        help="Query expansion from the verified hits (on by default here; see `query`).",
    ),
    chamfer: ChamferMode = ChamferOption,
    ranking_length: int | None = typer.Option(
        None,
        "--ranking-length",
        min=1,
        help="Images ranked per query (default: the whole collection, verified hits first by "
        "inliers, then every other image by bag-of-words score). mAP_at_100 in the report is the "
        "mAP of the rankings cut at 100.",
    ),
    report: Path | None = typer.Option(None, help="Write the JSON report here."),
    rankings: Path | None = typer.Option(None, help="Write the verified rankings (TSV) here."),
    plot: Path | None = typer.Option(None, help="Draw precision-recall curves (PNG) here."),
    html: Path | None = typer.Option(
        None,
        "--html",
        help="Write a self-contained HTML page here: the table, the curves and each benchmark's "
        "worst queries with their top hits.",
    ),
    output_format: ReportFormat = typer.Option(
        ReportFormat.JSON,
        "--format",
        help="stdout: json (the report; the summary table goes to stderr unless -q) or table "
        "(the summary only).",
    ),
    quiet: bool = QuietOption,
) -> None:
    """Measure retrieval quality and speed on benchmarks (see the README for the metrics)."""
    from viewfinder.service.evaluation.evaluate import (
        RANKING_LENGTH,
        EvaluationOptions,
        evaluate,
        write_report,
    )
    from viewfinder.service.evaluation.report_table import eval_header, format_table

    options = EvaluationOptions(
        search=SearchParams(
            top_k=RANKING_LENGTH,
            verify=verify,
            min_inliers=min_inliers,
            matching=matching,
            ranking=ranking,
            assignment=assignment,
            expand=expand,
            chamfer=chamfer,
        ).options(shortlist, norm),
        ranking_length=ranking_length,
    )
    with reported_errors():
        result = evaluate(
            benchmarks,
            workdir,
            options,
            rankings,
            plot,
            progress=not quiet,
            index_location=index,
            html_path=html,
        )
        if report:
            write_report(result, report)
    table = format_table(result, eval_header)
    if output_format is ReportFormat.TABLE:
        typer.echo(table)
        return
    if not quiet:
        typer.echo(table, err=True)
    typer.echo(json.dumps(result, indent=2, default=float))


@bench.command("ranking")
def bench_ranking(
    num_images: int = typer.Option(_R.num_images, help="Synthetic images in the index."),
    words_per_image: int = typer.Option(_R.words_per_image, help="Visual words per image."),
    num_words: int = typer.Option(
        _R.num_words,
        help="Vocabulary size (0: the law's index's, 156,014 words; 424,746 for real).",
    ),
    num_queries: int = typer.Option(_R.num_queries, help="Queries timed."),
    law: WordLaw = typer.Option(
        _R.law,
        help="Word frequencies: measured (the benchmarks and 10^5 synthetic distractors), "
        "real (the benchmarks and 16,376 real photos) or zipf.",
    ),
    zipf: float = typer.Option(_R.zipf, help="Zipf exponent of word frequencies, with --law zipf."),
    ranking: RankingMode = RankingOption,
    code_dims: int = typer.Option(
        _R.code_dims,
        min=0,
        max=128,
        help="Bytes of random descriptor code stored per feature (0 = none), as an 8-bit code "
        "of that many dimensions takes; `build --code-dims N` keeps 4-bit codes, N / 2 bytes.",
    ),
    workdir: Path | None = typer.Option(
        None, help="Where to put the index (default: a temporary folder)."
    ),
    seed: int = typer.Option(_R.seed, help="Seed of the synthetic words, signatures and geometry."),
    in_memory: bool = typer.Option(
        False,
        "--in-memory",
        help="Write nothing: time scoring alone on postings generated in memory.",
    ),
    max_postings: int = typer.Option(
        _R.max_postings,
        min=0,
        help="The ranking's cap on postings read per query, rarest words first (0 = none).",
    ),
    weak_geometry: bool = typer.Option(
        False,
        "--wgc",
        help="With --in-memory: give each occurrence an angle and a scale, and time every "
        "query without and then with weak geometric consistency on the same postings.",
    ),
) -> None:
    """Ranking latency and index size on a synthetic index; prints a JSON line last."""
    options = RankingBenchmarkOptions(
        num_images=num_images,
        words_per_image=words_per_image,
        num_words=num_words,
        num_queries=num_queries,
        law=WordLaw(law).value,
        zipf=zipf,
        hamming=RankingMode(ranking) is RankingMode.HAMMING,
        code_dims=code_dims,
        seed=seed,
        in_memory=in_memory,
        max_postings=max_postings,
        weak_geometry=weak_geometry,
    )
    result = run_ranking_benchmark(options, workdir, progress=True)
    typer.echo(json.dumps(result))


@bench.command("shards")
def bench_shards(
    num_images: int = typer.Option(_B.num_images, min=1, help="Synthetic images, over all shards."),
    shards: int = typer.Option(
        _B.num_shards,
        "--shards",
        min=1,
        help="Shards: Dask actors, one per one-thread worker process of a local cluster.",
    ),
    words_per_image: int = typer.Option(_B.words_per_image, min=1, help="Visual words per image."),
    num_words: int = typer.Option(
        _B.num_words,
        min=0,
        help="Vocabulary size (0: the law's index's, 156,014 words; 424,746 for real).",
    ),
    num_queries: int = typer.Option(_B.num_queries, min=1, help="Queries timed."),
    law: WordLaw = typer.Option(
        _B.law,
        help="Word frequencies: measured (the benchmarks and 10^5 synthetic distractors), "
        "real (the benchmarks and 16,376 real photos) or zipf.",
    ),
    zipf: float = typer.Option(_B.zipf, help="Zipf exponent of word frequencies, with --law zipf."),
    seed: int = typer.Option(_B.seed, help="Seed of the synthetic words, signatures and queries."),
    shortlist: int = typer.Option(
        _B.shortlist, min=1, help="Images each shard returns and the merged ranking keeps."
    ),
    max_postings: int = typer.Option(
        _B.max_postings,
        min=0,
        help="The ranking's cap on postings read per query, over all shards (0 = none).",
    ),
    dask_malloc_trim: bool = typer.Option(
        _B.dask_malloc_trim,
        "--dask-malloc-trim/--no-dask-malloc-trim",
        help="Keep Dask's MALLOC_TRIM_THRESHOLD_=65536 in the shards' worker processes "
        "(default: glibc's own, as in one process).",
    ),
    quiet: bool = QuietOption,
) -> None:
    """Sharded ranking latency on a synthetic collection in memory; prints a JSON line last.

    Each query's postings are generated in memory on the shards (not timed); timed at the
    coordinator: both ranking phases on every shard, the population sum and the merge."""
    from viewfinder.service.evaluation.shard_benchmark import run_shard_benchmark

    with reported_errors():
        options = ShardBenchmarkOptions(
            num_images=num_images,
            num_shards=shards,
            words_per_image=words_per_image,
            num_words=num_words,
            num_queries=num_queries,
            law=WordLaw(law).value,
            zipf=zipf,
            shortlist=shortlist,
            max_postings=max_postings,
            seed=seed,
            dask_malloc_trim=dask_malloc_trim,
        )
        result = run_shard_benchmark(options, progress=not quiet)
    typer.echo(json.dumps(result))


@bench.command("build")
def bench_build(
    images_dir: Path = typer.Argument(..., help="Folder of images to build an index of."),
    workers: int = typer.Option(0, help="Extraction processes (0 = one per core)."),
    workdir: Path | None = typer.Option(
        None, help="Where to put the indexes (default: a temporary folder)."
    ),
    vocabulary_size: VocabularySize = typer.Option(
        VocabularySize.AUTO, "--vocabulary-size", help="As for `viewfinder build`."
    ),
    kmeans: KMeansEngine = typer.Option(
        KMeansEngine.SKLEARN, "--kmeans", help="As for `viewfinder build`."
    ),
    quiet: bool = QuietOption,
) -> None:
    """Build throughput against pure SIFT extraction of a folder; prints a JSON line last."""
    from viewfinder.indexer.build import BuildOptions
    from viewfinder.indexer.vocabulary import VocabularyOptions
    from viewfinder.service.evaluation.build_benchmark import (
        BuildBenchmarkOptions,
        run_build_benchmark,
    )

    with reported_errors():
        vocabulary = VocabularyOptions(sizing=VocabularySize(vocabulary_size).value, kmeans=kmeans)
        options = BuildBenchmarkOptions(build=BuildOptions(workers=workers, vocabulary=vocabulary))
        result = run_build_benchmark(images_dir, options, workdir, progress=not quiet)
    typer.echo(json.dumps(result))


@bench.command("scale")
def bench_scale(
    benchmarks: list[Path] = typer.Argument(..., help="benchmark.json files (or their folders)."),
    distractors: int | None = typer.Option(
        None,
        "--distractors",
        min=0,
        help="Distractor images added to the index (with --as-photos: default every photo; "
        "past their number, perturbed views of them).",
    ),
    workdir: Path = typer.Option(
        ...,
        "--workdir",
        help="Folder for the index, the distractor pool and cached "
        "query features (reused by a re-run with the same "
        "benchmarks, --distractors and --seed).",
    ),
    index: str | None = typer.Option(
        None,
        "--index",
        "-i",
        help="The index to build and search: a SQLite file or an SQLAlchemy URL, e.g. a "
        "PostgreSQL database (default: WORKDIR/index.sqlite).",
    ),
    report: Path = typer.Option(..., "--report", help="Write the JSON report here."),
    verify: VerifyMode = VerifyOption,
    ranking: RankingMode = RankingOption,
    assignment: int = AssignmentOption,
    chamfer: ChamferMode = ChamferOption,
    seed: int = typer.Option(0, help="Seed of the distractors (and of the demo-photo pool views)."),
    distractor_images: Path | None = typer.Option(
        None,
        "--distractor-images",
        help="A folder of photos unrelated to the benchmarks to draw the distractors' "
        "descriptors from (default: views of scikit-image's photos), or with --as-photos the "
        "distractors themselves.",
    ),
    as_photos: bool = typer.Option(
        False,
        "--as-photos",
        help="Index the photos of --distractor-images themselves (ids distractor/<path>) "
        "through the normal build, and seeded perturbed views of them past their number, "
        "instead of synthetic distractors.",
    ),
    depth: int = typer.Option(
        VocabularyOptions().depth,
        "--depth",
        min=1,
        max=8,
        help="Most levels of the vocabulary tree (10^depth leaves), as for `viewfinder build`.",
    ),
    vocabulary_from: VocabularyFrom = typer.Option(
        VocabularyFrom.COLLECTION,
        "--vocabulary-from",
        help="With --as-photos: train the vocabulary on the whole collection (as a user's "
        "build does) or on the benchmarks' images only.",
    ),
    workers: int = typer.Option(
        0, min=0, help="Extraction and distractor processes (0 = one per core)."
    ),
    max_postings: int = typer.Option(
        _S.scoring.max_postings,
        min=0,
        help="The ranking's cap on postings read per query (0 = none). A tenth of "
        "a cap shows what that cap does at ten times as many images.",
    ),
    quiet: bool = QuietOption,
) -> None:
    """Quality, speed and size of one index of the benchmarks plus N distractors: real photos
    (--as-photos) or synthetic bags of real RootSIFT descriptors; prints a summary and writes
    eval's report plus sizes per table, build times and peak memory."""
    from viewfinder.indexer.build import BuildOptions
    from viewfinder.service.evaluation.evaluate import RANKING_LENGTH, write_report
    from viewfinder.service.evaluation.scale_benchmark import (
        ScaleBenchmarkOptions,
        run_scale_benchmark,
    )
    from viewfinder.service.evaluation.scale_report import format_summary

    if distractors is None and not as_photos:
        raise typer.BadParameter("--distractors is needed without --as-photos")
    if as_photos and distractor_images is None:
        raise typer.BadParameter("--as-photos needs --distractor-images DIR")
    options = ScaleBenchmarkOptions(
        num_distractors=distractors or 0,
        seed=seed,
        search=with_max_postings(
            SearchParams(
                top_k=RANKING_LENGTH,
                verify=verify,
                ranking=ranking,
                assignment=assignment,
                chamfer=chamfer,
            ).options(),
            max_postings,
        ),
        build=BuildOptions(workers=workers, vocabulary=VocabularyOptions(depth=depth)),
        distractor_images=distractor_images,
        as_photos=as_photos,
        vocabulary_from=vocabulary_from,
    )
    with reported_errors():
        result = run_scale_benchmark(benchmarks, workdir, options, not quiet, index)
        write_report(result, report)
    typer.echo(format_summary(result))
    typer.echo(f"report: {report}")
