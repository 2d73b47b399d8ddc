"""A reader that stops reading (`viewfinder export --out - | head -1`) ends a command
quietly with status 141; a broken pipe that is not standard output stays an error."""

from __future__ import annotations

import errno
import os
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path

import pytest
import typer
from demo_index import BuiltIndex, copy_index

from viewfinder.service.cli.closed_output import CLOSED_OUTPUT_STATUS, stdout_closed
from viewfinder.service.cli.options import reported_errors

#: The `viewfinder` program, run as the console script runs it.
PROGRAM = [sys.executable, "-c", "from viewfinder.service.cli import app; app()"]


def _with_closed_stdout(*args: str) -> subprocess.CompletedProcess[str]:
    """Run `viewfinder ARGS` with a standard output whose reader has already gone."""
    read, write = os.pipe()
    os.close(read)
    try:
        return subprocess.run(
            [*PROGRAM, *args], stdout=write, stderr=subprocess.PIPE, text=True, timeout=120
        )
    finally:
        os.close(write)


@pytest.fixture(scope="module")
def index_file(built_index: BuiltIndex, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return copy_index(built_index.path, tmp_path_factory.mktemp("closed-output"))


@pytest.mark.parametrize(
    "args",
    [
        ["export", "--out", "-"],
        ["stats"],
        ["stats", "--json"],
        ["query", "QUERY"],
        ["query", "QUERY", "--json"],
        ["prepare", "-q"],  # its progress bar aside
        ["build", "--help"],
        ["--help"],
    ],
    ids=" ".join,
)
def test_a_closed_stdout_ends_quietly_with_status_141(
    args: list[str], index_file: Path, built_index: BuiltIndex
) -> None:
    query = str(built_index.collection.queries[0].path)
    args = [query if a == "QUERY" else a for a in args]
    if "--help" not in args:
        args += ["--index", str(index_file)]
    result = _with_closed_stdout(*args)
    assert result.returncode == CLOSED_OUTPUT_STATUS == 141, result.stderr
    assert result.stderr == ""


@contextmanager
def pipe_as_stdout() -> Iterator[int]:
    """`sys.stdout` on the writing end of a new pipe (set inside the test: pytest's capture
    sets its own between a fixture and the test); yields the reading end."""
    read, write = os.pipe()
    stream = os.fdopen(write, "w")
    saved, sys.stdout = sys.stdout, stream
    try:
        yield read
    finally:
        sys.stdout = saved
        stream.close()
        with suppress(OSError):  # closed by the test
            os.close(read)


def test_only_a_broken_pipe_on_a_stdout_without_reader_counts() -> None:
    broken = BrokenPipeError(errno.EPIPE, "Broken pipe")
    with pipe_as_stdout() as read:
        assert not stdout_closed(broken)  # the pipe still has its reader
        os.close(read)
        assert stdout_closed(broken)
        assert not stdout_closed(OSError(errno.ENOSPC, "No space left on device"))


def test_a_broken_pipe_elsewhere_is_reported(capsys: pytest.CaptureFixture[str]) -> None:
    with pipe_as_stdout(), pytest.raises(typer.Exit) as ended, reported_errors():
        raise BrokenPipeError(errno.EPIPE, "Broken pipe")
    assert ended.value.exit_code == 2
    assert capsys.readouterr().err == "error: [Errno 32] Broken pipe\n"
