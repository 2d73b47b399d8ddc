"""Option declarations and error handling shared by the commands."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import NoReturn

import click
import typer

from viewfinder.service.cli.closed_output import stdout_closed
from viewfinder.storage.database import FaultKind, storage_fault

IndexOption = typer.Option(
    ...,
    "--index",
    "-i",
    help="Index file (SQLite), SQLAlchemy URL, or a sharded index's layout file (.toml).",
)
QuietOption = typer.Option(False, "--quiet", "-q", help="No progress bars.")

#: Expected failures of a command: printed as one line, exit status 2, no traceback.
EXPECTED_ERRORS: tuple[type[Exception], ...] = (OSError, ValueError, RuntimeError)


def fail(message: object) -> NoReturn:
    """Print `error: message` on stderr and exit with status 2."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(2)


@contextmanager
def reported_errors(*kinds: type[Exception]) -> Iterator[None]:
    """Turn the expected failures (`kinds`, or `EXPECTED_ERRORS`) and the storage faults
    (a full disk, a read-only index, a lock held too long, a server gone) into `fail`."""
    try:
        yield
    except (typer.Exit, click.exceptions.Exit, click.exceptions.Abort, click.ClickException):
        raise  # `fail`, usage errors: already said (the Exit and Abort classes are RuntimeErrors)
    except tuple(kinds or EXPECTED_ERRORS) as exc:
        if stdout_closed(exc):
            raise  # the reader has gone: not a failure (`closed_output`)
        fail(exc)
    except Exception as exc:
        fault = storage_fault(exc)
        if fault is None:
            raise
        detail = fault.detail.splitlines()[0] if fault.detail else fault.kind.value
        fail(f"the index {_FAULT_WORDS[fault.kind]} ({detail})")


#: How a command's failure names each storage fault.
_FAULT_WORDS = {
    FaultKind.NO_SPACE: "has no space left: nothing more was written",
    FaultKind.READ_ONLY: "cannot be written (its file, folder or database is read-only)",
    FaultKind.BUSY: "is locked by another writer: retry shortly",
    FaultKind.UNAVAILABLE: "cannot be reached or read",
}
