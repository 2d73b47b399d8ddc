"""Option declarations and error handling shared by the commands."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import NoReturn

import typer

IndexOption = typer.Option(..., "--index", "-i", help="Index file (SQLite) or SQLAlchemy URL.")
QuietOption = typer.Option(False, "--quiet", "-q", help="No progress bars.")

#: Expected failures of a command: printed as one line, exit status 2, no traceback.
EXPECTED_ERRORS: tuple[type[Exception], ...] = (OSError, ValueError, RuntimeError)


def fail(message: object) -> NoReturn:
    """Print `error: message` on stderr and exit with status 2."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(2)


@contextmanager
def reported_errors(*kinds: type[Exception]) -> Iterator[None]:
    """Turn the expected failures (`kinds`, or `EXPECTED_ERRORS`) into `fail`."""
    try:
        yield
    except kinds or EXPECTED_ERRORS as exc:
        fail(exc)
