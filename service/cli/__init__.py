"""The `viewfinder` command line: one module per command group, loaded when used.

`viewfinder --help` lists the commands without importing any of them (OpenCV, SQLAlchemy,
scikit-learn and FastAPI together cost seconds to import); a command's own module is
imported when it runs or shows its own help.
"""

from __future__ import annotations

import importlib
import sys
from typing import Any

import typer
from typer.core import TyperCommand, TyperGroup

from viewfinder.service.cli.closed_output import quiet_when_output_closed

#: Command name → (module under `viewfinder.service.cli`, its short help). The short help
#: must equal the first line of the command's docstring (a test checks it).
COMMANDS: dict[str, tuple[str, str]] = {
    "build": (
        "index",
        "Index every image under IMAGES_DIR (training the vocabulary first if needed).",
    ),
    "train": (
        "index",
        "Train the vocabulary tree only (on a sample of IMAGES_DIR) and store it in the index.",
    ),
    "prepare": (
        "index",
        "Merge posting segments, purge deleted images, freeze the weighting, measure hubness.",
    ),
    "stats": ("index", "Print the index's counts, size and state since the last prepare."),
    "add": ("images", "Index image files, replacing images of the same ids."),
    "delete": ("images", "Remove images from the index: they never appear in a result again."),
    "export": (
        "images",
        "Write one JSON line per image of the index: image_id, width, height, metadata, added_at.",
    ),
    "query": ("query", "Search the index with IMAGES and print the hits."),
    "eval": (
        "evaluate",
        "Measure retrieval quality and speed on benchmarks (see the README for the metrics).",
    ),
    "bench": ("evaluate", "Speed benchmarks."),
    "shards": ("shards", "Create and inspect sharded indexes."),
    "serve": (
        "serve",
        "Serve the HTTP API and the web page on an index built with `viewfinder build`.",
    ),
    "demo": ("serve", "Index a folder (or a generated demo collection) and serve it."),
}


def load_command(name: str) -> Any:
    """The real command `name` (a click command built by typer), importing its module."""
    module = importlib.import_module(f"{__name__}.{COMMANDS[name][0]}")
    command = typer.main.get_command(module.app)
    return getattr(command, "commands", {}).get(name, command)


class LazyGroup(TyperGroup):
    """A group whose listing comes from `COMMANDS` and whose commands load on use."""

    def list_commands(self, ctx: Any) -> list[str]:
        return list(COMMANDS)

    def get_command(self, ctx: Any, cmd_name: str) -> Any:
        # Used for listings only: `resolve_command` loads the real command to run it.
        if cmd_name not in COMMANDS:
            return None
        return TyperCommand(cmd_name, help=COMMANDS[cmd_name][1], short_help=COMMANDS[cmd_name][1])

    def resolve_command(self, ctx: Any, args: list[str]) -> tuple[str | None, Any, list[str]]:
        name = args[0] if args else ""
        if name in COMMANDS:
            return name, load_command(name), args[1:]
        return super().resolve_command(ctx, args)

    def make_context(self, *args: Any, **kwargs: Any) -> Any:
        with quiet_when_output_closed():  # `viewfinder --help | head -1`
            return super().make_context(*args, **kwargs)

    def invoke(self, ctx: Any) -> Any:
        with quiet_when_output_closed():  # every command's output, its help included
            result = super().invoke(ctx)
            sys.stdout.flush()  # what is still buffered fails here, not at exit
            return result


app = typer.Typer(
    cls=LazyGroup,
    no_args_is_help=True,
    rich_markup_mode=None,  # plain-text help, as every command's (`command.CommandApp`)
    help="Viewfinder: find the images of a collection that show the same object as a photo.",
)


def package_version() -> str:
    """The installed distribution's version (its package metadata)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("viewfinder")
    except PackageNotFoundError:
        return "unknown (not installed)"


def _print_version(value: bool) -> None:
    if value:
        typer.echo(f"viewfinder {package_version()}")
        raise typer.Exit()


@app.callback()
def main(
    show_version: bool = typer.Option(
        False,
        "--version",
        callback=_print_version,
        is_eager=True,
        help="Print the version and exit.",
    ),
) -> None:
    """Viewfinder: find the images of a collection that show the same object as a photo."""
