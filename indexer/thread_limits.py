"""Thread limits of the native libraries behind NumPy, scikit-learn and faiss (BLAS,
OpenMP), through threadpoolctl.

The products of this engine are small (a cell's codes against tens of query rows, a node's
k-means, a `(3000, 128)` projection), and it runs several processes or threads per core
already: on a busy machine, waking library threads for such a product costs more than the
product itself. So the bulk build's workers, the vocabulary's small nodes, the distractor
generators and every query hold these libraries to one thread.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager
from typing import Any

from threadpoolctl import ThreadpoolController, threadpool_limits


def one_thread(user_api: str | None = "blas") -> Any:
    """Hold the loaded libraries of `user_api` ("blas", "openmp"; None: all) to one thread
    from now until the returned limiter's context exits (or `restore_original_limits()`)."""
    return threadpool_limits(limits=1, user_api=user_api)


def one_thread_factory(
    user_api: str | None = "blas",
) -> Callable[[], AbstractContextManager[object]]:
    """`one_thread` for a limit entered many times (once per k-means node): the libraries
    loaded now are found once, and each call only sets their thread counts."""
    controller = ThreadpoolController()
    return lambda: controller.limit(limits=1, user_api=user_api)


class SharedOneThread:
    """`one_thread(user_api)` while any user is inside, reference-counted: the limit is
    process-wide, and users may overlap in threads (queries served concurrently).

    OpenBLAS can ignore a limit set from a thread other than the main one once an earlier
    limit has been restored, so a server holds it from its main thread for its whole life
    (its lifespan), and the queries' own uses, in worker threads, nest inside that.

    The libraries are found once, at the first use (as `one_thread_factory` does): finding
    them scans the loaded shared objects, a few milliseconds that a process running one
    query after another (the CLI, an evaluation) would otherwise pay at every query."""

    def __init__(self, user_api: str | None = "blas") -> None:
        self.user_api = user_api
        self._lock = threading.Lock()
        self._users = 0
        self._limiter: Any = None
        self._limit: Callable[[], Any] | None = None  # `one_thread_factory`'s, at first use

    @contextmanager
    def __call__(self) -> Iterator[None]:
        with self._lock:
            if self._users == 0:
                if self._limit is None:
                    self._limit = one_thread_factory(self.user_api)
                self._limiter = self._limit()
            self._users += 1
        try:
            yield
        finally:
            with self._lock:
                self._users -= 1
                if self._users == 0:
                    self._limiter.restore_original_limits()
                    self._limiter = None
