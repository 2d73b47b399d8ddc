"""Thread limits of the native libraries."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from threadpoolctl import threadpool_info

from viewfinder.indexer.thread_limits import SharedOneThread, one_thread, one_thread_factory


def _blas_threads() -> set[int]:
    np.ones((2, 2)) @ np.ones((2, 2))  # BLAS is loaded
    return {int(i["num_threads"]) for i in threadpool_info() if i["user_api"] == "blas"}


def test_one_thread_holds_blas_until_restored():
    before = _blas_threads()
    limiter = one_thread("blas")
    assert _blas_threads() == {1}
    limiter.restore_original_limits()
    assert _blas_threads() == before
    with one_thread(None):
        assert _blas_threads() == {1}
    assert _blas_threads() == before


@pytest.mark.parametrize("make", [one_thread_factory, SharedOneThread])
def test_a_limit_found_once_is_set_again_each_time_it_is_entered(make):
    # Both find the libraries once and set their thread counts at every entry.
    before = _blas_threads()
    limit = make("blas")
    for _ in range(3):
        with limit():
            assert _blas_threads() == {1}
        assert _blas_threads() == before


def test_a_shared_limit_stays_while_any_thread_is_inside():
    before = _blas_threads()
    shared = SharedOneThread("blas")
    inside, leave, seen = threading.Event(), threading.Event(), []

    def user() -> None:
        with shared():
            inside.set()
            leave.wait(10)

    other = threading.Thread(target=user)
    other.start()
    inside.wait(10)
    with shared():
        seen.append(_blas_threads())
    seen.append(_blas_threads())  # the other thread is still inside
    leave.set()
    other.join(10)
    assert seen == [{1}, {1}] and _blas_threads() == before
