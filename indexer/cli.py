"""Command-line commands of the indexer: `viewfinder build` and `viewfinder train`."""

from __future__ import annotations

from pathlib import Path

import typer

from indexer.build import BuildOptions, build_folder, find_images, train_index
from indexer.descriptor_code import DescriptorCodeOptions
from indexer.features import FeatureOptions
from indexer.indexing import Indexer, IndexingOptions, load_tree
from indexer.decode import DecodeOptions
from indexer.vocabulary import VocabularyOptions
from storage.index_store import IndexStore, IndexStoreError

IndexOption = typer.Option(..., "--index", "-i", help="Index file (SQLite) or SQLAlchemy URL.")


def build_options(branching: int, depth: int, max_keypoints: int, max_side: int, workers: int,
                  batch_size: int, seed: int, code_dims: int) -> BuildOptions:
    """Map command-line flags onto the options dataclasses (defaults live there)."""
    return BuildOptions(
        batch_size=batch_size, workers=workers,
        descriptor_code=DescriptorCodeOptions(dims=code_dims, seed=seed) if code_dims > 0 else None,
        vocabulary=VocabularyOptions(branching=branching, depth=depth, seed=seed),
        indexing=IndexingOptions(features=FeatureOptions(max_keypoints=max_keypoints,
                                                         decode=DecodeOptions(max_side=max_side))))


_D = BuildOptions()
# Flags shared by `build` and `train` (typer option declarations can be reused).
BranchingOption = typer.Option(_D.vocabulary.branching, help="Vocabulary tree branching k.")
DepthOption = typer.Option(_D.vocabulary.depth, help="Vocabulary tree depth L.")
MaxKeypointsOption = typer.Option(_D.indexing.features.max_keypoints, help="SIFT keypoints kept per image.")
MaxSideOption = typer.Option(_D.indexing.features.decode.max_side, help="Longest side images are shrunk to, px.")
WorkersOption = typer.Option(_D.workers, help="Extraction processes (0 = one per core).")
SeedOption = typer.Option(_D.vocabulary.seed, help="Seed of the vocabulary training.")
CodeDimsOption = typer.Option(_D.descriptor_code.dims if _D.descriptor_code else 0, min=0, max=128,
                              help="Bytes of descriptor code kept per feature for matching (0 = none).")
QuietOption = typer.Option(False, "--quiet", "-q", help="No progress bars.")


def register(app: typer.Typer) -> None:
    """Add the indexer's commands to the `viewfinder` application."""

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
        quiet: bool = QuietOption,
    ) -> None:
        """Index every image under IMAGES_DIR (training the vocabulary first if needed).

        Re-running skips images already indexed; an interrupted run resumes."""
        options = build_options(branching, depth, max_keypoints, max_side, workers, batch_size, seed,
                                code_dims)
        try:
            store = IndexStore(index)
            summary = build_folder(store, images_dir, options, progress=not quiet)
        except (IndexStoreError, NotADirectoryError, ValueError) as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from exc
        typer.echo(f"indexed {summary.indexed}, already indexed {summary.skipped}, "
                   f"failed {len(summary.failed)} in {summary.seconds:.1f} s"
                   + (" (vocabulary trained)" if summary.trained else ""))
        for image_id, reason in summary.failed:
            typer.echo(f"  failed: {image_id}: {reason}")
        typer.echo(f"index: {store.describe()}")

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
        quiet: bool = QuietOption,
    ) -> None:
        """Train the vocabulary tree only (on a sample of IMAGES_DIR) and save it in the index."""
        options = build_options(branching, depth, max_keypoints, max_side, workers, _D.batch_size, seed,
                                code_dims)
        try:
            store = IndexStore(index)
            if load_tree(store) is not None:
                raise IndexStoreError("the index already has a vocabulary")
            files = find_images(images_dir)
            if not files:
                raise ValueError(f"no images under {images_dir}")
            tree = train_index(store, files, options, progress=not quiet)
        except (IndexStoreError, NotADirectoryError, ValueError) as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from exc
        typer.echo(f"vocabulary: {tree.num_words} words (k={branching}, L={depth})")

    @app.command()
    def prepare(index: str = IndexOption) -> None:
        """Recompute norms and merge posting segments (after many online adds or deletes)."""
        try:
            store = IndexStore(index, create=False)
            Indexer(store).prepare()
        except IndexStoreError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from exc
        typer.echo(f"index: {store.describe()}")
