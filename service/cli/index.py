"""`viewfinder build`, `train`, `prepare` and `stats`: making an index, and what it holds."""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from enum import Enum
from pathlib import Path

import typer

from viewfinder.indexer.build import BuildOptions, train_index
from viewfinder.indexer.decode import DecodeOptions
from viewfinder.indexer.descriptor_code import DescriptorCodeOptions
from viewfinder.indexer.features import FeatureOptions
from viewfinder.indexer.image_files import find_images
from viewfinder.indexer.indexing import IndexingOptions
from viewfinder.indexer.vocabulary import KMeansEngine, VocabularyOptions
from viewfinder.service.cli.build_failures import load_failed, update_failed
from viewfinder.service.cli.command import CommandApp
from viewfinder.service.cli.display import describe_index, describe_stats, megabytes, plural
from viewfinder.service.cli.options import IndexOption, QuietOption, fail, reported_errors
from viewfinder.service.search.hubness import HUBNESS
from viewfinder.service.search.index_location import create_index, open_index
from viewfinder.service.search.visual_index import PrepareSummary
from viewfinder.storage.database import database_url, masked_url, sqlite_file
from viewfinder.storage.index_store import IndexStore, IndexStoreError
from viewfinder.storage.shard_layout import is_layout

app = CommandApp()


class VocabularySize(str, Enum):
    """`VocabularyOptions.sizing`: how deep the tree is grown."""

    AUTO = "auto"  # sized to the collection, at most --depth levels
    MAX = "max"  # always --depth levels (at most branching^depth leaves)


_D = BuildOptions()
#: The default of --vocabulary-size, from `VocabularyOptions`.
_DEFAULT_SIZE = VocabularySize(_D.vocabulary.sizing)


def build_options(
    branching: int,
    depth: int,
    max_keypoints: int,
    max_side: int,
    workers: int,
    batch_size: int,
    seed: int,
    code_dims: int,
    vocabulary_size: VocabularySize = _DEFAULT_SIZE,
    kmeans: KMeansEngine = _D.vocabulary.kmeans,
    cluster: str = _D.cluster,
) -> BuildOptions:
    """Map command-line flags onto the options dataclasses (defaults live there; `kmeans`
    is the engine enum of `VocabularyOptions`, which also checks a plain string)."""
    return BuildOptions(
        batch_size=batch_size,
        workers=workers,
        cluster=cluster,
        descriptor_code=DescriptorCodeOptions(dims=code_dims, seed=seed) if code_dims > 0 else None,
        vocabulary=VocabularyOptions(
            branching=branching,
            depth=depth,
            seed=seed,
            sizing=VocabularySize(vocabulary_size).value,
            kmeans=kmeans,
        ),
        indexing=IndexingOptions(
            features=FeatureOptions(
                max_keypoints=max_keypoints, decode=DecodeOptions(max_side=max_side)
            )
        ),
    )


# Flags shared by `build` and `train` (typer option declarations can be reused).
BranchingOption = typer.Option(_D.vocabulary.branching, help="Vocabulary tree branching k.")
DepthOption = typer.Option(
    _D.vocabulary.depth,
    help="Vocabulary tree depth L (the most levels with --vocabulary-size auto).",
)
VocabularySizeOption = typer.Option(
    _D.vocabulary.sizing,
    "--vocabulary-size",
    help="auto: the smallest depth (at most --depth) whose branching^depth leaves are at least "
    "a quarter of the training descriptors (with branching 10: 4 levels for 38 520 "
    "descriptors, 6 from 400 000); max: always --depth levels.",
)
KMeansOption = typer.Option(
    _D.vocabulary.kmeans,
    "--kmeans",
    help="k-means engine of the vocabulary: sklearn (default trees) or faiss (much faster).",
)
MaxKeypointsOption = typer.Option(
    _D.indexing.features.max_keypoints,
    help="SIFT keypoints kept per image (a new index records it).",
)
MaxSideOption = typer.Option(
    _D.indexing.features.decode.max_side,
    help="Longest side images are shrunk to, px (a new index records it).",
)
WorkersOption = typer.Option(_D.workers, help="Extraction processes (0 = one per core).")
ClusterOption = typer.Option(
    _D.cluster,
    "--cluster",
    metavar="ADDRESS|local:N",
    help="Extract on a Dask cluster instead of --workers: the address of a running scheduler "
    "(tcp://host:8786; the workers read the images at the same paths) or local:N "
    "(N one-thread worker processes here). Needs pip install 'viewfinder[cluster]'.",
)
SeedOption = typer.Option(_D.vocabulary.seed, help="Seed of the vocabulary training.")
_CODE = DescriptorCodeOptions()
CodeDimsOption = typer.Option(
    _D.descriptor_code.dims if _D.descriptor_code else 0,
    min=0,
    max=128,
    help=f"Dimensions of the descriptor code kept per feature for matching: principal "
    f"components at {_CODE.bits} bits each, so {_CODE.dims} take "
    f"{_CODE.dims * _CODE.bits // 8} bytes (an even number; 0 = no code).",
)


def _check_cluster(cluster: str) -> None:
    """Refuse a malformed --cluster, or one without Dask installed, before touching the index."""
    if cluster:
        from viewfinder.indexer.cluster import parse_cluster  # imports Dask

        parse_cluster(cluster)


def describe_prepare(summary: PrepareSummary) -> str:
    size = (
        f", {megabytes(summary.bytes_before)} → {megabytes(summary.bytes_after)}"
        if summary.bytes_before is not None and summary.bytes_after is not None
        else ""
    )
    return (
        f"prepared: weighting frozen over {plural(summary.num_images, 'image')} "
        f"({summary.num_weighted_words} weighted words){size} in {summary.seconds:.1f} s"
    )


def new_sqlite_file(index: str) -> Path | None:
    """The file of the SQLite index `index` when there is none yet (None when it exists or
    `index` is a database server's URL or a shard layout)."""
    if is_layout(index):
        return None
    try:
        path = sqlite_file(database_url(index))
    except Exception:  # noqa: BLE001 — an unusable location: the command reports it
        return None
    return path if path is not None and not path.exists() else None


@contextmanager
def removed_if_left_empty(index: str) -> Iterator[None]:
    """Delete the SQLite index a failed command created, when it holds neither a vocabulary
    nor an image (an interrupted build that trained or indexed something keeps its work)."""
    path = new_sqlite_file(index)
    if path is None:
        yield
        return
    try:
        yield
    except BaseException:
        if path.exists() and _is_empty(index):
            for leftover in (
                path,
                Path(f"{path}-wal"),
                Path(f"{path}-shm"),
                Path(f"{path}-journal"),
            ):
                leftover.unlink(missing_ok=True)
        raise


def _is_empty(index: str) -> bool:
    try:
        store = IndexStore(index, create=False)
    except IndexStoreError:
        return False
    try:
        return store.load_vocabulary() is None and store.count_images() == 0
    finally:
        store.close()


@app.command()
def build(
    images_dir: Path = typer.Argument(..., help="Folder of images; ids are paths relative to it."),
    index: str = IndexOption,
    branching: int = BranchingOption,
    depth: int = DepthOption,
    max_keypoints: int = MaxKeypointsOption,
    max_side: int = MaxSideOption,
    workers: int = WorkersOption,
    cluster: str = ClusterOption,
    batch_size: int = typer.Option(_D.batch_size, help="Images per committed transaction."),
    seed: int = SeedOption,
    code_dims: int = CodeDimsOption,
    vocabulary_size: VocabularySize = VocabularySizeOption,
    kmeans: KMeansEngine = KMeansOption,
    quiet: bool = QuietOption,
    retry_failed: bool = typer.Option(
        False, "--retry-failed", help="Also retry the images an earlier build could not index."
    ),
) -> None:
    """Index every image under IMAGES_DIR (training the vocabulary first if needed).

    Re-running skips images already indexed; an interrupted run resumes. Images an earlier
    run could not index are recorded in the index and skipped too, unless --retry-failed.
    An existing index keeps the extraction settings it records."""
    options = build_options(
        branching,
        depth,
        max_keypoints,
        max_side,
        workers,
        batch_size,
        seed,
        code_dims,
        vocabulary_size,
        kmeans,
        cluster,
    )
    with reported_errors():
        _check_cluster(cluster)
        files = find_images(images_dir)
        if not files and new_sqlite_file(index) is not None:
            fail(f"no images under {images_dir}: nothing to index")
        with removed_if_left_empty(index), create_index(index) as visual_index:
            before = load_failed(visual_index.store)
            held = (
                set() if retry_failed else {image_id for image_id, _ in files if image_id in before}
            )
            summary = visual_index.build(
                [f for f in files if f[0] not in held], options, progress=not quiet
            )
            update_failed(
                visual_index.store,
                before,
                summary.failed,
                visual_index.live_image_ids() if before else set(),
            )
            description = visual_index.store.describe()
    typer.echo(
        f"indexed {summary.indexed}, already indexed {summary.skipped}, "
        f"failed {len(summary.failed)} in {summary.seconds:.1f} s"
        + (" (vocabulary trained)" if summary.trained else "")
    )
    for image_id, reason in summary.failed:
        typer.echo(f"  failed: {image_id}: {reason}")
    if held:
        typer.echo(
            f"not retried: {plural(len(held), 'image')} that failed in an earlier build "
            f"(listed by `viewfinder stats --failed --index {masked_url(index)}`; "
            "retry them with --retry-failed)"
        )
    typer.echo(f"index: {describe_index(index, description)}")


@app.command()
def train(
    images_dir: Path = typer.Argument(..., help="Folder of images to train on."),
    index: str = IndexOption,
    branching: int = BranchingOption,
    depth: int = DepthOption,
    max_keypoints: int = MaxKeypointsOption,
    max_side: int = MaxSideOption,
    workers: int = WorkersOption,
    cluster: str = ClusterOption,
    seed: int = SeedOption,
    code_dims: int = CodeDimsOption,
    vocabulary_size: VocabularySize = VocabularySizeOption,
    kmeans: KMeansEngine = KMeansOption,
    quiet: bool = QuietOption,
) -> None:
    """Train the vocabulary tree only (on a sample of IMAGES_DIR) and store it in the index."""
    options = build_options(
        branching,
        depth,
        max_keypoints,
        max_side,
        workers,
        _D.batch_size,
        seed,
        code_dims,
        vocabulary_size,
        kmeans,
        cluster,
    )
    with reported_errors():
        _check_cluster(cluster)
        files = find_images(images_dir)
        if not files:
            fail(f"no images under {images_dir}")
        with removed_if_left_empty(index), create_index(index) as visual_index:
            if visual_index.tree is not None:
                fail("the index already has a vocabulary")
            tree = train_index(visual_index, files, options, progress=not quiet)
    typer.echo(
        f"vocabulary: {tree.num_words} words (k={tree.options.branching}, L={tree.options.depth}, "
        f"{tree.options.kmeans})"
    )


@app.command()
def prepare(
    index: str = IndexOption,
    hub_sample: int = typer.Option(
        HUBNESS.sample,
        "--hub-sample",
        min=0,
        help="Most images of the collection ranked as queries to measure each image's "
        "hubness, whose score is then damped (0: no damping). At most a tenth of the "
        "collection; one under 6,000 images is not surveyed.",
    ),
    quiet: bool = QuietOption,
) -> None:
    """Merge posting segments, purge deleted images, freeze the weighting, measure hubness.

    Run it after many online adds or deletes: until then, scores use the weighting of the
    last prepare. Images that score high against every query (pages of text, repeated
    patterns) are found by ranking a sample of the collection's own images, and their
    scores are damped."""
    hubness = replace(HUBNESS, sample=hub_sample)
    with reported_errors():
        with open_index(index, upgrade=True) as visual_index:
            summary = visual_index.prepare(hubness=hubness, progress=not quiet)
            description = visual_index.store.describe()
    typer.echo(describe_prepare(summary))
    typer.echo(f"index: {describe_index(index, description)}")


@app.command()
def stats(
    index: str = IndexOption,
    as_json: bool = typer.Option(False, "--json", help="Print the figures as one JSON object."),
    failed: bool = typer.Option(
        False,
        "--failed",
        help="List the images builds could not index, with why "
        "(one JSON object per line with --json).",
    ),
) -> None:
    """Print the index's counts, size and state since the last prepare.

    The figures are those of the HTTP API's `GET /v1/stats`, and `build_failures`: the
    images builds could not index (listed by --failed)."""
    with reported_errors():
        with open_index(index, require_vocabulary=False) as visual_index:
            figures = visual_index.stats()
            failures = load_failed(visual_index.store)
    if failed:
        for image_id, reason in sorted(failures.items()):
            typer.echo(
                json.dumps({"image_id": image_id, "reason": reason})
                if as_json
                else f"{image_id}: {reason}"
            )
        return
    figures["build_failures"] = len(failures)
    if as_json:
        typer.echo(json.dumps(figures))
        return
    for line in describe_stats(figures):
        typer.echo(line)
    if failures:
        typer.echo(
            f"{plural(len(failures), 'image')} could not be indexed by a build "
            f"(list: viewfinder stats --failed --index {masked_url(index)})"
        )
