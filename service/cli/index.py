"""`viewfinder build`, `viewfinder train` and `viewfinder prepare`: making an index."""

from __future__ import annotations

from enum import Enum
from pathlib import Path

import typer

from viewfinder.indexer.build import BuildOptions, find_images, train_index
from viewfinder.indexer.decode import DecodeOptions
from viewfinder.indexer.descriptor_code import DescriptorCodeOptions
from viewfinder.indexer.features import FeatureOptions
from viewfinder.indexer.indexing import IndexingOptions
from viewfinder.indexer.vocabulary import VocabularyOptions
from viewfinder.service.cli.options import IndexOption, QuietOption, fail, reported_errors
from viewfinder.service.search.visual_index import PrepareSummary, VisualIndex

app = typer.Typer()


class VocabularySize(str, Enum):
    """`VocabularyOptions.sizing`: how deep the tree is grown."""

    AUTO = "auto"  # sized to the collection, at most --depth levels
    MAX = "max"  # always --depth levels (at most branching^depth leaves)


class KMeansEngine(str, Enum):
    """`VocabularyOptions.kmeans`."""

    SKLEARN = "sklearn"
    FAISS = "faiss"


def build_options(branching: int, depth: int, max_keypoints: int, max_side: int, workers: int,
                  batch_size: int, seed: int, code_dims: int,
                  vocabulary_size: VocabularySize = VocabularySize(VocabularyOptions().sizing),
                  kmeans: KMeansEngine = KMeansEngine(VocabularyOptions().kmeans)) -> BuildOptions:
    """Map command-line flags onto the options dataclasses (defaults live there)."""
    return BuildOptions(
        batch_size=batch_size, workers=workers,
        descriptor_code=DescriptorCodeOptions(dims=code_dims, seed=seed) if code_dims > 0 else None,
        vocabulary=VocabularyOptions(branching=branching, depth=depth, seed=seed,
                                     sizing=VocabularySize(vocabulary_size).value, kmeans=KMeansEngine(kmeans).value),
        indexing=IndexingOptions(features=FeatureOptions(max_keypoints=max_keypoints,
                                                         decode=DecodeOptions(max_side=max_side))))


_D = BuildOptions()
# Flags shared by `build` and `train` (typer option declarations can be reused).
BranchingOption = typer.Option(_D.vocabulary.branching, help="Vocabulary tree branching k.")
DepthOption = typer.Option(_D.vocabulary.depth, help="Vocabulary tree depth L (the most levels with "
                                                     "--vocabulary-size auto).")
VocabularySizeOption = typer.Option(
    _D.vocabulary.sizing, "--vocabulary-size",
    help="auto: the smallest depth (at most --depth) whose branching^depth leaves are at least a quarter "
         "of the training descriptors (with branching 10: 4 levels for 38 520 descriptors, 6 from 400 000); "
         "max: always --depth levels.")
KMeansOption = typer.Option(_D.vocabulary.kmeans, "--kmeans",
                            help="k-means engine of the vocabulary: sklearn (default trees) or faiss (much faster).")
MaxKeypointsOption = typer.Option(_D.indexing.features.max_keypoints,
                                  help="SIFT keypoints kept per image (a new index records it).")
MaxSideOption = typer.Option(_D.indexing.features.decode.max_side,
                             help="Longest side images are shrunk to, px (a new index records it).")
WorkersOption = typer.Option(_D.workers, help="Extraction processes (0 = one per core).")
SeedOption = typer.Option(_D.vocabulary.seed, help="Seed of the vocabulary training.")
CodeDimsOption = typer.Option(_D.descriptor_code.dims if _D.descriptor_code else 0, min=0, max=128,
                              help="Bytes of descriptor code kept per feature for matching (0 = none).")


def describe_prepare(summary: PrepareSummary) -> str:
    size = (f", {summary.bytes_before / 1e6:.1f} → {summary.bytes_after / 1e6:.1f} MB"
            if summary.bytes_before is not None and summary.bytes_after is not None else "")
    return (f"prepared: weighting frozen over {summary.num_images} images "
            f"({summary.num_weighted_words} weighted words){size} in {summary.seconds:.1f} s")


@app.command()
def build(
    images_dir: Path = typer.Argument(..., help="Folder of images; ids are paths relative to it."),
    index: str = IndexOption,
    branching: int = BranchingOption,
    depth: int = DepthOption,
    max_keypoints: int = MaxKeypointsOption,
    max_side: int = MaxSideOption,
    workers: int = WorkersOption,
    batch_size: int = typer.Option(_D.batch_size, help="Images per committed transaction."),
    seed: int = SeedOption,
    code_dims: int = CodeDimsOption,
    vocabulary_size: VocabularySize = VocabularySizeOption,
    kmeans: KMeansEngine = KMeansOption,
    quiet: bool = QuietOption,
) -> None:
    """Index every image under IMAGES_DIR (training the vocabulary first if needed).

    Re-running skips images already indexed; an interrupted run resumes. An existing index
    keeps the extraction settings it records."""
    options = build_options(branching, depth, max_keypoints, max_side, workers, batch_size, seed, code_dims,
                            vocabulary_size, kmeans)
    with reported_errors():
        files = find_images(images_dir)
        with VisualIndex.create(index) as visual_index:
            summary = visual_index.build(files, options, progress=not quiet)
            description = visual_index.store.describe()
    typer.echo(f"indexed {summary.indexed}, already indexed {summary.skipped}, "
               f"failed {len(summary.failed)} in {summary.seconds:.1f} s"
               + (" (vocabulary trained)" if summary.trained else ""))
    for image_id, reason in summary.failed:
        typer.echo(f"  failed: {image_id}: {reason}")
    typer.echo(f"index: {description}")


@app.command()
def train(
    images_dir: Path = typer.Argument(..., help="Folder of images to train on."),
    index: str = IndexOption,
    branching: int = BranchingOption,
    depth: int = DepthOption,
    max_keypoints: int = MaxKeypointsOption,
    max_side: int = MaxSideOption,
    workers: int = WorkersOption,
    seed: int = SeedOption,
    code_dims: int = CodeDimsOption,
    vocabulary_size: VocabularySize = VocabularySizeOption,
    kmeans: KMeansEngine = KMeansOption,
    quiet: bool = QuietOption,
) -> None:
    """Train the vocabulary tree only (on a sample of IMAGES_DIR) and store it in the index."""
    options = build_options(branching, depth, max_keypoints, max_side, workers, _D.batch_size, seed, code_dims,
                            vocabulary_size, kmeans)
    with reported_errors():
        files = find_images(images_dir)
        if not files:
            fail(f"no images under {images_dir}")
        with VisualIndex.create(index) as visual_index:
            if visual_index.tree is not None:
                fail("the index already has a vocabulary")
            tree = train_index(visual_index, files, options, progress=not quiet)
    typer.echo(f"vocabulary: {tree.num_words} words (k={tree.options.branching}, L={tree.options.depth}, "
               f"{tree.options.kmeans})")


@app.command()
def prepare(index: str = IndexOption) -> None:
    """Freeze the weighting, merge posting segments and purge deleted images.

    Run it after many online adds or deletes: until then, scores use the weighting of the
    last prepare."""
    with reported_errors():
        with VisualIndex.open(index, upgrade=True) as visual_index:
            summary = visual_index.prepare()
            description = visual_index.store.describe()
    typer.echo(describe_prepare(summary))
    typer.echo(f"index: {description}")
