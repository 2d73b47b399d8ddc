"""Progress bars: one factory, `progress_bar`, for every bar the jobs show.

On a terminal a bar redraws often (tqdm's default); when stderr is a file or a pipe (a CI
log, `2> build.log`, a container's log) each redraw is a new line, so it redraws at most
once a second there.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable
from typing import Any, TypeVar

from tqdm import tqdm

#: Least time between two redraws when stderr is not a terminal, seconds.
LOG_REFRESH_SECONDS = 1.0
#: Least time between two redraws on a terminal, seconds (tqdm's default).
TERMINAL_REFRESH_SECONDS = 0.1

T = TypeVar("T")


def refresh_seconds() -> float:
    """Least time between two redraws of a bar on this process's stderr."""
    stream = sys.stderr
    try:
        interactive = bool(stream is not None and stream.isatty())
    except (AttributeError, ValueError):  # closed or replaced by an object without isatty
        interactive = False
    return TERMINAL_REFRESH_SECONDS if interactive else LOG_REFRESH_SECONDS


def progress_bar(
    iterable: Iterable[T] | None = None, *, enabled: bool = True, **kwargs: Any
) -> tqdm:
    """A tqdm bar (`desc`, `total`, `unit`… as for tqdm) drawn on stderr, hidden unless
    `enabled`, redrawn at most every `refresh_seconds()`."""
    kwargs.setdefault("mininterval", refresh_seconds())
    return tqdm(iterable, disable=not enabled, **kwargs)
