"""`viewfinder shards`: writing and inspecting a sharded index's layout file."""

from __future__ import annotations

import typer

from viewfinder.service.cli.command import CommandApp
from viewfinder.service.cli.options import fail, reported_errors
from viewfinder.service.search.index_location import create_index, open_index
from viewfinder.storage.shard_layout import ShardLayoutError, init_layout, read_layout

app = CommandApp()
shards = CommandApp(help="Create and inspect sharded indexes.", no_args_is_help=True)
app.add_typer(shards, name="shards")


@shards.callback()
def shards_group() -> None:
    """Create and inspect sharded indexes."""


@shards.command("init")
def init(
    layout: str = typer.Argument(..., help="Layout file to write (for example shards.toml)."),
    num_shards: int = typer.Option(..., "--shards", "-n", help="Number of shards.", min=1),
    base: str = typer.Option(
        ...,
        "--base",
        help="Folder of the shards' SQLite files (relative to the layout file's folder), or "
        "a PostgreSQL URL whose database name the shards' databases are named after.",
    ),
    vocabulary_from: str | None = typer.Option(
        None,
        "--vocabulary-from",
        help="An index whose vocabulary and settings every shard gets now (for example to "
        "spread a collection already indexed over shards): the build then trains none.",
    ),
) -> None:
    """Write a layout file of N empty shards; pass it as --index to any command.

    Every image then lives on one shard, chosen by a stable hash of its id. The shards'
    files are created by the first command that writes (`viewfinder build`)."""
    with reported_errors():
        written = init_layout(layout, num_shards, base)
        if vocabulary_from is not None:
            with open_index(vocabulary_from) as source, create_index(written.path) as sharded:
                sharded.set_vocabulary(source.require_tree(), source.settings)
    typer.echo(f"wrote {written.path}: {len(written.shards)} shards")
    for shard in written.shards:
        typer.echo(f"  {shard.name}: {shard.location}")
    if vocabulary_from is not None:
        typer.echo(f"every shard has the vocabulary of {vocabulary_from}")


@shards.command("list")
def list_shards(
    layout: str = typer.Argument(..., help="Layout file (for example shards.toml)."),
) -> None:
    """Print the shards of a layout file, in their numbering order."""
    try:
        read = read_layout(layout)
    except ShardLayoutError as exc:
        fail(exc)
    for shard in read.shards:
        typer.echo(f"{shard.name}\t{shard.location}")
