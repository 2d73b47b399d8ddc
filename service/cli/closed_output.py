"""A reader that stops reading ends the command quietly.

`viewfinder export --index photos.sqlite --out - | head -1`: once `head` has its line and
exits, the next write to standard output fails with `EPIPE` (Python ignores SIGPIPE). The
command then stops without a message and exits with status 141 (128 + SIGPIPE), which is
what a program killed by SIGPIPE reports, as `yes | head -1` does; a shell without
`pipefail` reports the pipeline's last command's status anyway.

Only a write to standard output ends quietly: a broken pipe elsewhere (to a worker, a
server) is an error like any other.
"""

from __future__ import annotations

import errno
import os
import select
import signal
import sys
from collections.abc import Iterator
from contextlib import contextmanager

import typer

#: Exit status of a command whose standard output was closed by its reader.
CLOSED_OUTPUT_STATUS = 128 + signal.SIGPIPE


def _stdout_fd() -> int | None:
    try:
        return sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # replaced by a stream with no file
        return None


def stdout_closed(exc: BaseException) -> bool:
    """Whether `exc` is a broken pipe and standard output is a pipe (or socket) whose
    reader has gone; when that cannot be asked (standard output with no file descriptor,
    as a test runner's capture, or no `poll`), any broken pipe counts."""
    if not isinstance(exc, OSError) or exc.errno != errno.EPIPE:
        return False
    fd = _stdout_fd()
    if fd is None or not hasattr(select, "poll"):
        return True
    poller = select.poll()
    poller.register(fd, select.POLLOUT)
    return any(events & (select.POLLERR | select.POLLHUP) for _, events in poller.poll(0))


def end_quietly() -> typer.Exit:
    """Point standard output at the null device (what is still buffered would fail again
    when Python flushes it at exit, and print a traceback) and return the `typer.Exit`
    to raise."""
    fd = _stdout_fd()
    if fd is not None:
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, fd)
        os.close(null)
    return typer.Exit(CLOSED_OUTPUT_STATUS)


@contextmanager
def quiet_when_output_closed() -> Iterator[None]:
    """Turn a write to a closed standard output inside the block into `end_quietly`."""
    try:
        yield
    except OSError as exc:
        if not stdout_closed(exc):
            raise
        raise end_quietly() from None
