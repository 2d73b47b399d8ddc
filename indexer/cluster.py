"""The bulk build's tasks on a Dask distributed cluster (`BuildOptions.cluster`).

`ClusterWorkers` has the interface of the build's local process pool
(`viewfinder.indexer.build._Workers`): `map` computes a task function of each item and
yields the results in the order of the items, `share` makes the vocabulary tree available
to the tasks, `processes` hands `map` to the vocabulary trainer. The build's passes are the
same with either: the same task functions (decoding, SIFT, the training sample, quantisation,
descriptor codes and signatures) run on the cluster's workers, and this process writes what
comes back in batches.

A cluster is named by the address of a running scheduler (`tcp://host:8786`) or by
`local:N`, a `LocalCluster` of N worker processes of one thread each on this machine,
started for the build and stopped after it. The workers read the images at the paths this
process names them by: on a remote cluster the folder must be at the same path on every
worker (a shared filesystem). Files this process writes for the tasks (the tree's working
copy, the features the training pass keeps for indexing, the vocabulary trainer's
descriptors) are used only where the workers share this machine's files (`local:N`); a
remote cluster receives the tree through a worker plugin, extracts the training images
again when indexing them, and leaves the vocabulary's k-means to this process.

Dask reschedules the tasks of a worker that dies, and recomputes results it held; a task
that Dask gives up on (`KilledWorker`, after `distributed.scheduler.allowed-failures`
deaths of the workers running it) or that is cancelled is submitted again, at most
`resubmissions` times, so a lost worker costs time, never the build. Importing this module
imports Dask, which only a build given a cluster does.
"""

from __future__ import annotations

import uuid
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import CancelledError
from contextlib import ExitStack, suppress
from itertools import count, islice
from pathlib import Path
from typing import Any, Protocol

try:
    import dask
    from distributed import Client, Future, KilledWorker, LocalCluster, WorkerPlugin
except ImportError as exc:  # the `cluster` extra is not installed
    raise RuntimeError(
        "a build on a Dask cluster needs Dask: pip install 'viewfinder[cluster]'"
    ) from exc

#: `--cluster local:N`: a cluster of N worker processes on this machine.
LOCAL_PREFIX = "local:"
#: Thread-count variables Dask's nannies set by default (`distributed.nanny.pre-spawn-environ`).
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
#: Submissions of one task after Dask gave up on it or cancelled it.
RESUBMISSIONS = 3
#: Tasks in flight per worker thread: enough that no worker waits for the next task, few
#: enough that results not yet written stay a bounded amount of the cluster's memory.
TASKS_PER_THREAD = 4
#: Tasks in flight at least (a remote cluster may have no workers yet when the map starts).
MIN_TASKS_IN_FLIGHT = 32


class _Saveable(Protocol):
    def save(self, folder: Path) -> None: ...


def parse_cluster(spec: str) -> tuple[str, int]:
    """`(scheduler address, 0)` for an address such as `tcp://host:8786`, `("", N)` for
    `local:N`; ValueError for anything else."""
    if spec.startswith(LOCAL_PREFIX):
        workers = spec[len(LOCAL_PREFIX) :]
        if not workers.isdigit() or int(workers) < 1:
            raise ValueError(f"--cluster {spec!r}: local:N needs a number of workers N ≥ 1")
        return "", int(workers)
    if "://" not in spec:
        raise ValueError(
            f"--cluster {spec!r} is neither a scheduler address (tcp://host:8786) nor local:N"
        )
    return spec, 0


class _RunOnEachWorker(WorkerPlugin):
    """Calls `setup()` on every worker of the cluster, those that join later included."""

    def __init__(self, setup: Callable[[], None]):
        self._setup = setup

    def setup(self, worker: Any) -> None:
        self._setup()


class _SharedObject(WorkerPlugin):
    """`install(key, value)` on every worker, those that join later included, and
    `install(key, None)` when the plugin is removed."""

    def __init__(self, install: Callable[[str, Any], None], key: str, value: Any):
        self._install, self._key, self._value = install, key, value

    def setup(self, worker: Any) -> None:
        self._install(self._key, self._value)

    def teardown(self, worker: Any) -> None:
        self._install(self._key, None)


#: Where a local cluster's nannies take the environment of their workers from.
WORKER_ENVIRON = "distributed.nanny.pre-spawn-environ"


def serving_settings(malloc_trim: bool = False) -> dict[str, Any]:
    """Dask settings for a client whose actors serve queries (to set while `connect`
    makes it): calls go straight to the actors' workers, not relayed by the scheduler;
    and, unless `malloc_trim`, a local cluster's workers keep glibc's own allocator
    settings (Dask's nannies set `MALLOC_TRIM_THRESHOLD_`, which turns off glibc's adaptive
    mmap threshold: every large array is then mapped, faulted in and unmapped again)."""
    settings: dict[str, Any] = {"distributed.client.direct-to-workers": True}
    if not malloc_trim:
        settings[f"{WORKER_ENVIRON}.MALLOC_TRIM_THRESHOLD_"] = None
    return settings


def connect(address: str, num_local_workers: int, stack: ExitStack) -> Client:
    """A client of the scheduler at `address`, or of a new `LocalCluster` of
    `num_local_workers` one-thread worker processes (when `address` is empty), both closed
    with `stack`. See `parse_cluster`."""
    if not num_local_workers:
        return stack.enter_context(Client(address))
    # The nannies of a local cluster live in this process and put their `pre-spawn-environ`
    # into its environment: thread counts set there would reach the OpenMP runtime this
    # process loads afterwards for the vocabulary's k-means, whose larger nodes depend on it.
    # The tasks hold their own threads to one (`prepare_worker`, `one_thread`), as in the
    # process pool.
    with dask.config.set({f"{WORKER_ENVIRON}.{name}": None for name in THREAD_VARIABLES}):
        cluster = stack.enter_context(
            LocalCluster(
                n_workers=num_local_workers,
                threads_per_worker=1,
                processes=True,
                dashboard_address=None,
            )
        )
    client = stack.enter_context(Client(cluster))
    client.wait_for_workers(num_local_workers)
    return client


class ClusterWorkers:
    """The build's worker pool on a Dask cluster (see the module docstring), connected on
    first use and kept for all the build's passes.

    `prepare_worker()` runs once in each worker process (one OpenCV and BLAS thread per
    task thread); `install_tree(key, tree)` makes a tree the one tasks name `key` by, in a
    worker process (`None` forgets it).
    """

    def __init__(
        self,
        spec: str,
        prepare_worker: Callable[[], None],
        install_tree: Callable[[str, Any], None],
        resubmissions: int = RESUBMISSIONS,
    ):
        self.address, self.num_local_workers = parse_cluster(spec)
        #: Whether the tasks see this process's files: true of a local cluster only.
        self.shares_files = self.num_local_workers > 0
        self.resubmissions = resubmissions
        self._prepare_worker, self._install_tree = prepare_worker, install_tree
        self._stack = ExitStack()
        self._client: Client | None = None
        self._in_flight = MIN_TASKS_IN_FLIGHT

    def __enter__(self) -> ClusterWorkers:
        return self

    def __exit__(self, *exc: object) -> None:
        self._stack.close()

    def _start(self) -> Client:
        if self._client is not None:
            return self._client
        client = connect(self.address, self.num_local_workers, self._stack)
        self._client = client
        self._register(_RunOnEachWorker(self._prepare_worker))
        self._in_flight = max(
            MIN_TASKS_IN_FLIGHT, TASKS_PER_THREAD * sum(client.nthreads().values())
        )
        return client

    def _register(self, plugin: WorkerPlugin) -> str:
        """Register `plugin` on the cluster's workers until the pool closes; its name."""
        client = self._client
        assert client is not None
        name = f"viewfinder-{uuid.uuid4().hex}"
        client.register_plugin(plugin, name=name)
        if (
            not self.num_local_workers
        ):  # a remote cluster outlives the build; a local one goes with it
            self._stack.callback(_unregister, client, name)
        return name

    def share(self, tree: _Saveable, folder: Path) -> str:
        """What the tasks' `_Pass` names `tree` by: on a local cluster, `folder`, where the
        tree is saved for the workers to map, as the process pool does; on a remote one, the
        key a worker plugin installs it under in every worker."""
        self._start()
        if self.shares_files:
            tree.save(folder)
            return str(folder)
        key = f"cluster:{uuid.uuid4().hex}"
        self._register(_SharedObject(self._install_tree, key, tree))
        return key

    def map(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[Any]:
        """`fn(item)` of each item, computed on the cluster, yielded in the order of the
        items. The first tasks are submitted before this returns."""
        self._start()
        todo = iter(items)
        pending = deque((item, self._submit(fn, item)) for item in islice(todo, self._in_flight))
        return self._in_order(fn, todo, pending)

    def processes(self) -> Callable[[Callable[[Any], Any], Sequence[Any]], Iterator[Any]] | None:
        """`map` for the vocabulary trainer when its tasks can read the files it writes for
        them (a local cluster); None otherwise, and it fits every node in this process."""
        self._start()
        return self.map if self.shares_files else None

    def _submit(self, fn: Callable[[Any], Any], item: Any, priority: int = 0) -> Future:
        assert self._client is not None
        return self._client.submit(fn, item, pure=False, priority=priority)

    def _in_order(
        self, fn: Callable[[Any], Any], todo: Iterator[Any], pending: deque[tuple[Any, Future]]
    ) -> Iterator[Any]:
        while pending:
            item, future = pending.popleft()
            pending.extend((more, self._submit(fn, more)) for more in islice(todo, 1))
            yield self._result(fn, item, future)

    def _result(self, fn: Callable[[Any], Any], item: Any, future: Future) -> Any:
        """The result of `future`, which computes `fn(item)`, submitting the task again
        (ahead of the others) when Dask gave up on it or it was cancelled."""
        for attempt in count():
            try:
                return future.result()
            except (KilledWorker, CancelledError):
                if attempt >= self.resubmissions:
                    raise
                future = self._submit(fn, item, priority=1)
        raise AssertionError("unreachable")


def _unregister(client: Client, name: str) -> None:
    # A scheduler that went away took its plugins with it: nothing to undo then.
    with suppress(OSError, TimeoutError, ValueError, KeyError):
        client.unregister_worker_plugin(name)
