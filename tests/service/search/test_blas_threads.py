"""Queries run BLAS on one thread."""

from __future__ import annotations

import numpy as np
from threadpoolctl import threadpool_info

from viewfinder.service.search.query import single_threaded_blas


def _blas_threads() -> set[int]:
    np.ones((2, 2)) @ np.ones((2, 2))  # BLAS is loaded
    return {int(i["num_threads"]) for i in threadpool_info() if i["user_api"] == "blas"}


def test_one_blas_thread_inside_and_the_original_count_after():
    before = _blas_threads()
    with single_threaded_blas():
        assert _blas_threads() == {1}
    assert _blas_threads() == before


def test_nested_queries_keep_the_limit_until_the_outer_one_leaves():
    before = _blas_threads()
    with single_threaded_blas():
        with single_threaded_blas():
            assert _blas_threads() == {1}
        assert _blas_threads() == {1}
    assert _blas_threads() == before
