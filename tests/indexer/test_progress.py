"""Progress bars: redrawn at most once a second when stderr is not a terminal."""

from __future__ import annotations

import io
import os
import sys

import pytest

from viewfinder.indexer.progress import (
    LOG_REFRESH_SECONDS,
    TERMINAL_REFRESH_SECONDS,
    progress_bar,
    refresh_seconds,
)


def test_bars_redraw_once_a_second_into_a_log_and_often_on_a_terminal(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(sys, "stderr", io.StringIO())
    assert refresh_seconds() == LOG_REFRESH_SECONDS == 1.0
    bar = progress_bar(total=3, desc="work")
    assert bar.mininterval == 1.0
    bar.close()
    leader, follower = os.openpty()
    with os.fdopen(follower, "w") as terminal:
        monkeypatch.setattr(sys, "stderr", terminal)
        assert refresh_seconds() == TERMINAL_REFRESH_SECONDS
        assert progress_bar(total=3, file=io.StringIO()).mininterval == TERMINAL_REFRESH_SECONDS
    os.close(leader)


def test_a_log_gets_one_line_per_second_not_one_per_update() -> None:
    log = io.StringIO()
    with progress_bar(total=10_000, desc="items", file=log) as bar:
        for _ in range(10_000):
            bar.update(1)
    drawn = [line for line in log.getvalue().replace("\r", "\n").splitlines() if line.strip()]
    assert len(drawn) <= 3  # the first draw, perhaps one a second later, the final one
    assert "10000/10000" in drawn[-1]


def test_a_disabled_bar_draws_nothing() -> None:
    log = io.StringIO()
    with progress_bar(range(5), enabled=False, file=log) as bar:
        assert sum(bar) == 10
    assert log.getvalue() == ""
