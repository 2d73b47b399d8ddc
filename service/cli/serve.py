"""`viewfinder serve` and `viewfinder demo`: the HTTP service."""

from __future__ import annotations

import copy
import os
from enum import Enum
from pathlib import Path
from typing import Any

import typer

from viewfinder.indexer.build import BuildOptions
from viewfinder.indexer.image_files import find_images
from viewfinder.indexer.vocabulary import VocabularyOptions
from viewfinder.service.api.readiness import default_build_command, try_open
from viewfinder.service.api.settings import ENV_PREFIX, Settings
from viewfinder.service.cli.command import CommandApp
from viewfinder.service.cli.options import fail, reported_errors
from viewfinder.service.evaluation.demo_collection import make_demo_collection
from viewfinder.service.search.visual_index import VisualIndex
from viewfinder.storage.database import masked_url
from viewfinder.storage.shard_layout import is_layout, read_layout

app = CommandApp()

#: Vocabulary of `viewfinder demo`: a few thousand words suit a collection of tens of images.
DEMO_VOCABULARY = VocabularyOptions(branching=8, depth=4)

_D = Settings.model_fields


class LogLevel(str, Enum):
    """`serve --log-level`: uvicorn's levels, most severe first."""

    CRITICAL = "critical"
    ERROR = "error"
    WARNING = "warning"
    INFO = "info"
    DEBUG = "debug"


def settings_from_flags(**flags: Any) -> Settings:
    """Settings from `VIEWFINDER_*` variables, overridden by the flags that were given (not None).

    The given flags are also exported as `VIEWFINDER_*` variables, so that worker processes
    started by uvicorn (which build the app with `app_from_environment`) see the same settings.
    """
    given = {k: v for k, v in flags.items() if v is not None}
    with reported_errors():  # a bad VIEWFINDER_* value: its message, no traceback
        settings = Settings(**given)
    for name, value in given.items():
        os.environ[ENV_PREFIX + name.upper()] = (
            str(value).lower() if isinstance(value, bool) else str(value)
        )
    return settings


def check_index(settings: Settings) -> None:
    """Before starting any worker: exit with a message when the index cannot be used (no
    location, a database that refuses the connection, an index this program cannot read);
    say what to do, and go on, when there is no index there yet (no SQLite file, an empty
    database, no vocabulary), since the server then waits for a build (`/readyz`)."""
    if not settings.index:
        fail("no index given (--index or VIEWFINDER_INDEX)")
    if settings.cluster:  # the shards open on the cluster's workers, once the server starts
        if not is_layout(settings.index):
            fail(f"--cluster serves a sharded index: {settings.index} is not a layout (.toml)")
        with reported_errors():
            read_layout(settings.index)
        return
    index, status = try_open(settings.index)
    if index is not None:
        index.close()
        return
    if not status.absent:
        fail(status.reason)
    command = settings.build_command or default_build_command(settings.index)
    typer.echo(
        f"warning: the index is not ready: {status.reason}. Build it first:\n    {command}\n"
        "the server starts anyway: /readyz and searches answer 503 until the index has a "
        "vocabulary, then it is used without a restart",
        err=True,
    )


def log_config(settings: Settings) -> dict[str, Any]:
    """uvicorn's logging set-up, with the service's own messages (`viewfinder.*`) shown in
    its format at the server's log level."""
    from uvicorn.config import LOGGING_CONFIG

    config = copy.deepcopy(LOGGING_CONFIG)
    config["loggers"]["viewfinder"] = {
        "handlers": ["default"],
        "level": settings.log_level.upper(),
        "propagate": False,
    }
    return config


def run_server(settings: Settings) -> None:
    """Serve the API with uvicorn (blocks until interrupted)."""
    import uvicorn

    if settings.workers > 1:
        uvicorn.run(
            "viewfinder.service.api.app:app_from_environment",
            factory=True,
            host=settings.host,
            port=settings.port,
            workers=settings.workers,
            log_level=settings.log_level,
            log_config=log_config(settings),
        )
    else:
        from viewfinder.service.api.app import create_app

        uvicorn.run(
            create_app(settings),
            host=settings.host,
            port=settings.port,
            log_level=settings.log_level,
            log_config=log_config(settings),
        )


@app.command()
def serve(
    index: str | None = typer.Option(
        None,
        "--index",
        "-i",
        help="Index file (SQLite), SQLAlchemy URL or sharded index layout (.toml) "
        "(env VIEWFINDER_INDEX).",
    ),
    cluster: str | None = typer.Option(
        None,
        "--cluster",
        help="Serve a sharded index's shards on Dask actors: local:N starts N shard "
        "workers here, tcp://host:8786 uses a running scheduler (env VIEWFINDER_CLUSTER).",
    ),
    host: str | None = typer.Option(
        None, help=f"Interface to listen on (default {_D['host'].default})."
    ),
    port: int | None = typer.Option(None, help=f"TCP port (default {_D['port'].default})."),
    workers: int | None = typer.Option(None, help="Worker processes (default 1)."),
    log_level: LogLevel | None = typer.Option(None, help="Least severe messages logged."),
) -> None:
    """Serve the HTTP API and the web page on an index built with `viewfinder build`.

    With no index there yet (or no vocabulary), the server starts anyway and answers 503 on
    /readyz and on searches until a build gives it one. Other settings (API keys, upload
    limits…) come from VIEWFINDER_* variables."""
    settings = settings_from_flags(
        index=index,
        cluster=cluster,
        host=host,
        port=port,
        workers=workers,
        log_level=LogLevel(log_level).value if log_level else None,
    )
    check_index(settings)
    run_server(settings)


@app.command()
def demo(
    images: Path | None = typer.Option(
        None,
        help="Folder of images to index; default: make a demo "
        "collection from scikit-image's photos.",
    ),
    workdir: Path = typer.Option(
        Path("viewfinder-demo"), help="Folder for the demo collection and index."
    ),
    index: str | None = typer.Option(
        None, "--index", "-i", help="Index file (default WORKDIR/index.sqlite)."
    ),
    host: str | None = typer.Option(None, help="Interface to listen on (default 127.0.0.1)."),
    port: int | None = typer.Option(None, help="TCP port (default 8000)."),
    branching: int = typer.Option(
        DEMO_VOCABULARY.branching, help="Vocabulary tree branching k (new index)."
    ),
    depth: int = typer.Option(DEMO_VOCABULARY.depth, help="Vocabulary tree depth L (new index)."),
    workers: int = typer.Option(0, help="Indexing processes (0 = one per core)."),
    no_serve: bool = typer.Option(False, "--no-serve", help="Build the index and exit."),
) -> None:
    """Index a folder (or a generated demo collection) and serve it.

    Open the printed URL and search with a photo of one of the images (see queries/)."""
    if images is None:
        collection = make_demo_collection(workdir)
        images_dir = collection.images_dir
        typer.echo(
            f"demo collection: {len(collection.queries)} images in {images_dir}, "
            f"warped copies to search with in {collection.queries_dir}"
        )
    else:
        images_dir = images
    location = index or str(workdir / "index.sqlite")
    options = BuildOptions(
        workers=workers, vocabulary=VocabularyOptions(branching=branching, depth=depth)
    )
    with reported_errors():
        files = find_images(images_dir)
        with VisualIndex.create(location) as visual_index:
            summary = visual_index.build(files, options, progress=True)
    typer.echo(
        f"indexed {summary.indexed}, already indexed {summary.skipped}, "
        f"failed {len(summary.failed)} in {summary.seconds:.1f} s; index: {masked_url(location)}"
    )
    if no_serve:
        return
    settings = settings_from_flags(index=location, host=host, port=port)
    typer.echo(f"open http://{settings.host}:{settings.port}/ (API docs at /docs)")
    run_server(settings)
