"""The k-means engines of the vocabulary training (`VocabularyOptions.kmeans`), each splitting
the nodes of one level of the tree into `branching` clusters.

- `"sklearn"` (`sklearn_kmeans`, the default): one scikit-learn `KMeans` per node on all its
  members, seeded in breadth-first order from the options' seed. Given a process pool (the
  bulk build's), it fits the many small nodes of a level in the pool's processes: the same
  tree, bit for bit.
- `"faiss"` (`FaissKMeans`): faiss k-means (scikit-learn's greedy k-means++ seeding, in
  numpy; Lloyd iterations in C++) on at most `branching × max_points_per_centre` sampled
  members of a node, then every member is assigned to its nearest centre. Much faster on
  the many small nodes of a deep tree, whose cost is per-call overhead, but its trees
  retrieve slightly worse, so it is not the default.

Both are deterministic for a given seed; the two engines give different trees. A
scikit-learn node of more than `_SKLEARN_CHUNK` members sums its Lloyd chunks per OpenMP
thread, so its centres (not its labels) also depend, in the last bits, on the training
process's OpenMP thread count; faiss trees do not.
"""

from __future__ import annotations

import os
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from viewfinder.indexer.thread_limits import one_thread_factory
from viewfinder.indexer.vocabulary import KMeansEngine, VocabularyOptions

#: `map_tasks(fn, items)`: `fn(item)` of each item, in order, computed in other processes of
#: this machine (a process pool's `imap`); `fn` is a module-level function.
TaskMap = Callable[[Callable[[Any], Any], Sequence[Any]], Iterator[Any]]

#: `split_level(nodes, members)`: for the node ids `nodes` of one level and their members
#: (`(n,) int64` rows of the training descriptors each), the `(labels (n,) int, centres
#: (branching, D) float32)` of each node's k-means, in order.
SplitLevel = Callable[[list[int], list[np.ndarray]], Iterator[tuple[np.ndarray, np.ndarray]]]


def import_kmeans(engine: KMeansEngine | str) -> Any:
    """Import the k-means engine `engine` (a `KMeansEngine` or its value, checked), which
    takes seconds, if it is not yet: the bulk build calls it while features are extracted.
    Returns scikit-learn's `KMeans` class or the faiss module (None when faiss is not
    installed).

    scikit-learn's OpenMP runtime is loaded with its idle threads set to sleep rather than
    spin (`OMP_WAIT_POLICY=PASSIVE` during the import, unless the policy is set already or
    the runtime loaded): a node's k-means enters dozens of short parallel regions, and on a
    busy machine a spinning thread takes the core from the one with work. The fits are the
    same, bit for bit.
    """
    if KMeansEngine(engine) is KMeansEngine.FAISS:
        try:
            import faiss
        except ImportError:
            return None
        return faiss
    if "OMP_WAIT_POLICY" in os.environ or "sklearn" in sys.modules:
        from sklearn.cluster import KMeans

        return KMeans
    with _import_lock:  # the environment is the process's: one import changes it at a time
        os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
        try:
            from sklearn.cluster import KMeans
        finally:
            os.environ.pop("OMP_WAIT_POLICY", None)
    return KMeans


_import_lock = threading.Lock()


# -- scikit-learn ---------------------------------------------------------------------------
#: Samples per chunk of scikit-learn's Lloyd iterations
#: (`sklearn.cluster._k_means_common.CHUNK_SIZE`), which it spreads over at most one thread
#: per chunk.
_SKLEARN_CHUNK = 256

#: A level's small nodes go to the pool when there are at least this many: a pool's process
#: imports scikit-learn on its first task, which costs seconds of CPU time and is worth it
#: only for many node fits.
_POOL_MIN_NODES = 2000
#: A pool task fits consecutive small nodes of at most this many members in all…
_TASK_MEMBERS = 4096
#: … and at most this many nodes.
_TASK_NODES = 64


def sklearn_kmeans(
    x: np.ndarray,
    options: VocabularyOptions,
    rng: np.random.Generator,
    map_tasks: TaskMap | None,
    folder: Path | None,
) -> SplitLevel:
    """scikit-learn k-means (k-means++ seeding) of each node of `(N, D) float32` descriptors
    `x` on all its members, seeded from `rng` in breadth-first order, one draw per node.

    A node of more than `_SKLEARN_CHUNK` members is fitted here on this process's OpenMP
    threads: scikit-learn sums its Lloyd chunks per thread, so its centres depend on the
    thread count. The smaller ones, nearly every node of a deep tree, do not (one chunk, one
    thread), and with `map_tasks` they are fitted in the pool's processes (`_fit_nodes`),
    batched, reading the training descriptors from a `.npy` file written in `folder`;
    without it, here. Either way they run with OpenMP held to one thread: scikit-learn's
    other parallel regions (the inertia) would wake the other threads several times per
    node, which costs more than the fit on a busy machine, and with `n_init=1` the inertia
    picks nothing. When this process's k-means runs on one thread anyway, every node goes
    to the pool.
    """
    kmeans = _SklearnFit()
    threaded = _sklearn_threads() > 1
    path = ""
    if map_tasks is not None and folder is not None:
        path = str(folder / "descriptors.npy")
        np.save(path, x)

    def split_level(
        nodes: list[int], members: list[np.ndarray]
    ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        # All the level's seeds first, one draw per node in breadth-first order.
        seeds = [int(rng.integers(2**31 - 1)) for _ in members]
        pooled = [
            i for i, m in enumerate(members) if path and (m.size <= _SKLEARN_CHUNK or not threaded)
        ]
        if not pooled or len(pooled) < _POOL_MIN_NODES:
            for node_members, seed in zip(members, seeds, strict=True):
                yield kmeans.fit(x, node_members, seed, options)
            return
        is_pooled = np.zeros(len(members), bool)
        is_pooled[pooled] = True
        # The large nodes first, on all threads, while the pool waits; then the pool.
        here = {
            i: kmeans.fit(x, members[i], seeds[i], options)
            for i in np.flatnonzero(~is_pooled).tolist()
        }
        tasks = [
            _NodeTask(
                path,
                options.branching,
                options.kmeans_iterations,
                np.concatenate([members[i] for i in batch]),
                np.array([members[i].size for i in batch]),
                [seeds[i] for i in batch],
            )
            for batch in _batches([members[i].size for i in pooled], pooled)
        ]
        fitted = (result for results in map_tasks(_fit_nodes, tasks) for result in results)
        for i in range(len(members)):
            yield next(fitted) if is_pooled[i] else here.pop(i)

    return split_level


@dataclass(frozen=True)
class _NodeTask:
    """Nodes for `_fit_nodes`: the `.npy` file of the training descriptors, and each node's
    members (`(sum of sizes,) int64` rows of it, node after node) and k-means seed."""

    path: str
    branching: int
    iterations: int
    members: np.ndarray
    sizes: np.ndarray
    seeds: list[int]


def _fit_nodes(task: _NodeTask) -> list[tuple[np.ndarray, np.ndarray]]:
    """`(labels, centres)` of each node of `task`, fitted as `_SklearnFit.fit` does here (in a
    pool's process: the descriptors are mapped from the file, not sent)."""
    global _process_fit
    x = np.asarray(np.load(task.path, mmap_mode="r"))
    options = VocabularyOptions(branching=task.branching, kmeans_iterations=task.iterations)
    kmeans = _process_fit = _process_fit or _SklearnFit()
    bounds = np.concatenate([[0], np.cumsum(task.sizes)]).tolist()
    return [
        kmeans.fit(x, task.members[bounds[j] : bounds[j + 1]], seed, options, one_thread=True)
        for j, seed in enumerate(task.seeds)
    ]


#: A pool process's `_SklearnFit`, made on its first task.
_process_fit: _SklearnFit | None = None


def _batches(sizes: list[int], items: list[int]) -> Iterator[list[int]]:
    """`items` in consecutive batches of at most `_TASK_MEMBERS` members (the sum of their
    `sizes`) and `_TASK_NODES` items, at least one item each: a pool task costs much less
    than a node's fit, but enough that one task per node would waste the pool."""
    batch: list[int] = []
    total = 0
    for size, item in zip(sizes, items, strict=True):
        if batch and (total + size > _TASK_MEMBERS or len(batch) >= _TASK_NODES):
            yield batch
            batch, total = [], 0
        batch.append(item)
        total += size
    if batch:
        yield batch


class _SklearnFit:
    """One node's scikit-learn k-means, in this process.

    scikit-learn's input checks are skipped (`assume_finite`, `skip_parameter_validation`:
    the descriptors are checked once by `train_vocabulary`), and `KMeans` works in place on
    the gathered copy of the node's members (`copy_x=False`) instead of copying it again;
    neither changes a bit of the fit.
    """

    def __init__(self) -> None:
        self.KMeans = import_kmeans(KMeansEngine.SKLEARN)
        import sklearn

        self.config = lambda: sklearn.config_context(
            assume_finite=True, skip_parameter_validation=True
        )
        self.one_thread = one_thread_factory("openmp")

    def fit(
        self,
        x: np.ndarray,
        members: np.ndarray,
        seed: int,
        options: VocabularyOptions,
        one_thread: bool = False,
    ) -> tuple[np.ndarray, np.ndarray]:
        """`(labels, centres)`: `(n,) int32` and `(branching, D) float32` of `x[members]`.
        One OpenMP thread for a node of at most `_SKLEARN_CHUNK` members (or with
        `one_thread`), else this process's threads."""
        km = self.KMeans(
            n_clusters=options.branching,
            n_init=1,
            max_iter=options.kmeans_iterations,
            random_state=seed,
            copy_x=False,
        )
        single = one_thread or members.size <= _SKLEARN_CHUNK
        with self.config(), self.one_thread() if single else nullcontext():
            labels = km.fit_predict(x[members])
        return labels, km.cluster_centers_


def _sklearn_threads() -> int:
    """The OpenMP threads scikit-learn's k-means runs on in this process (its own rule: the
    OpenMP limit, at most the physical cores)."""
    try:
        from sklearn.utils._openmp_helpers import _openmp_effective_n_threads
    except ImportError:  # another scikit-learn: assume threads, which keeps large nodes here
        return 2
    return int(_openmp_effective_n_threads())


# -- faiss ----------------------------------------------------------------------------------
#: A node with at least this many members × branching is clustered on all threads (OpenMP
#: inside faiss); smaller nodes, nearly all of a tree, on one thread, as their cost is
#: per-call overhead that OpenMP's start-up and barriers would only add to.
_OPENMP_MIN_DISTANCES = 1 << 20
#: Members assigned per faiss search on a node fitted on a sample (bounds the gathered copy).
_ASSIGN_CHUNK = 1 << 16
#: Seeding a node of at most this many points starts from the table of all their distances.
_SEEDING_TABLE_MAX = 48
#: Matrix products of at most this many multiply-adds, which OpenBLAS runs on one thread.
_MATMUL_MAX_WORK = 1 << 18


class FaissKMeans:
    """faiss k-means of the nodes of `(N, D) float32` descriptors `x`: greedy k-means++ seeds
    (`_kmeans_plusplus`), then at most `kmeans_iterations` Lloyd steps (fewer once the
    objective stops changing) on at most `branching × max_points_per_centre` of a node's
    members, sampled with a seed drawn from the options' seed and the node id; then every
    member goes to its nearest centre. `split_level` is the engine's `SplitLevel`.

    The seeds are drawn here, as scikit-learn draws them, rather than by faiss's own plain
    k-means++: trees so seeded quantise held-out descriptors better, and do not depend on
    the faiss version.

    Large nodes run on all the threads that threadpoolctl-style limits allow, small ones
    on one; faiss's OpenMP setting is restored on exit. A node's result does not depend on
    the number of threads.
    """

    def __init__(self, faiss, x: np.ndarray, options: VocabularyOptions):
        self.faiss, self.x, self.options = faiss, x, options
        cp = faiss.ClusteringParameters()
        cp.niter = options.kmeans_iterations
        cp.min_points_per_centroid = 1  # small nodes are normal in a tree: no warning
        cp.max_points_per_centroid = 1 << 30  # sampling is done here, reproducibly
        self.cp = cp  # seeds are given: faiss's own initialisation never runs
        per_centre = options.max_points_per_centre
        self.cap = options.branching * per_centre if per_centre > 0 else 0
        self.threads = _thread_budget()
        self.current_threads = -1

    def __enter__(self) -> FaissKMeans:
        self.saved_threads = self.faiss.omp_get_max_threads()
        return self

    def __exit__(self, *exc) -> None:
        self.faiss.omp_set_num_threads(self.saved_threads)

    def _use_threads(self, threads: int) -> None:
        if threads != self.current_threads:
            self.faiss.omp_set_num_threads(threads)
            self.current_threads = threads

    def split_level(
        self, nodes: list[int], members: list[np.ndarray]
    ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        k = self.options.branching
        index = self.faiss.IndexFlatL2(self.x.shape[1])  # holds a node's centres while it is split
        # The seeding's uniform draws of all the level's nodes at once, from the options' seed
        # and the level's first node (a generator per node would cost more than its seeding).
        uniforms = np.random.default_rng(
            [_node_seed(self.options.seed, nodes[0]), nodes[0]]
        ).random((len(nodes), k, _seeding_trials(k)))
        for node, node_members, node_uniforms in zip(nodes, members, uniforms, strict=True):
            large = node_members.size * k >= _OPENMP_MIN_DISTANCES
            self._use_threads(self.threads if large else 1)
            yield self._split(node, node_members, node_uniforms, index)

    def _split(
        self, node: int, members: np.ndarray, uniforms: np.ndarray, index
    ) -> tuple[np.ndarray, np.ndarray]:
        faiss, x, k = self.faiss, self.x, self.options.branching
        seed = _node_seed(self.options.seed, node)
        sampled = 0 < self.cap < members.size
        if sampled:
            rng = np.random.default_rng(seed)
            fit = members[np.sort(rng.choice(members.size, self.cap, replace=False))]
        else:
            fit = members
        xs = x if fit.size == x.shape[0] else x[fit]  # the root: no copy of everything
        clustering = faiss.Clustering(x.shape[1], k, self.cp)
        clustering.seed = seed
        faiss.copy_array_to_vector(_kmeans_plusplus(xs, uniforms).ravel(), clustering.centroids)
        index.reset()
        clustering.train(xs, index)  # leaves the final centres in the index
        if sampled:
            labels = np.empty(members.size, np.int64)
            for start in range(0, members.size, _ASSIGN_CHUNK):
                chunk = members[start : start + _ASSIGN_CHUNK]
                labels[start : start + chunk.size] = index.search(x[chunk], 1)[1][:, 0]
        else:
            labels = index.search(xs, 1)[1][:, 0]
        return labels, faiss.vector_float_to_array(clustering.centroids).reshape(k, x.shape[1])


def _seeding_trials(k: int) -> int:
    """Draws per seed of greedy k-means++: scikit-learn's 2 + ⌊ln k⌋."""
    return 2 + int(np.log(k))


def _kmeans_plusplus(x: np.ndarray, uniforms: np.ndarray) -> np.ndarray:
    """`(k, D)` seeds of `(n ≥ k, D)` points by greedy k-means++, as scikit-learn's: D²
    sampling (Arthur & Vassilvitskii, SODA 2007) where each seed is the best, by the
    potential it leaves, of `trials` draws; `uniforms` `(k, trials)` in [0, 1) make the
    draws."""
    n = x.shape[0]
    sq = np.einsum("nd,nd->n", x, x)
    # Small nodes, most of them: all squared distances at once, then each step only looks up.
    table = (
        np.maximum(sq[:, None] + sq - 2.0 * _products(x, x), 0.0)
        if n <= _SEEDING_TABLE_MAX
        else None
    )

    def distances(rows: np.ndarray) -> np.ndarray:
        if table is not None:
            return table[rows]
        return np.maximum((sq[rows, None] + sq) - 2.0 * _products(x[rows], x), 0.0)

    picks = [min(int(uniforms[0, 0] * n), n - 1)]
    closest = distances(np.array(picks))[0]  # squared distance of each point to the seeds
    wide = np.float64 if n > 4096 else None  # float32 sums are exact enough for small nodes
    for draws in uniforms[1:]:
        cumulative = closest.cumsum(dtype=wide)
        if cumulative[-1] > 0:
            candidates = cumulative.searchsorted(draws * cumulative[-1], side="right")
        else:  # every point already is a seed
            candidates = (draws * n).astype(np.int64)
        np.minimum(candidates, n - 1, out=candidates)
        # Each candidate's squared distances to the seeds, were it added.
        d = np.minimum(distances(candidates), closest)
        best = int(d.sum(axis=1).argmin())
        closest = d[best]
        picks.append(int(candidates[best]))
    return x[picks]


def _products(rows: np.ndarray, x: np.ndarray) -> np.ndarray:
    """`(t, n)` dot products of `(t, D)` rows with `(n, D)` points on this thread alone:
    BLAS would spread the larger products over its threads, which costs more than it saves
    at these sizes, the more so on a busy machine."""
    if rows.shape[0] * x.shape[0] * x.shape[1] <= _MATMUL_MAX_WORK:
        return rows @ x.T
    return np.einsum("td,nd->tn", rows, x)


def _node_seed(seed: int, node: int) -> int:
    """A 31-bit seed for the k-means of `node`, mixed from the training seed (splitmix64)."""
    mask = (1 << 64) - 1
    z = (seed * 0x9E3779B97F4A7C15 + (node + 1) * 0xD1B54A32D192ED03) & mask
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & mask
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & mask
    return (z ^ (z >> 31)) & 0x7FFFFFFF


def _thread_budget() -> int:
    """Threads for faiss: the usable cores, capped by the current limits of the BLAS and
    OpenMP libraries already loaded (`threadpoolctl.threadpool_limits`, `OMP_NUM_THREADS`…)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    try:
        from threadpoolctl import threadpool_info

        limits = [int(info["num_threads"]) for info in threadpool_info() if info.get("num_threads")]
    except Exception:  # threadpoolctl (a scikit-learn dependency) missing or failing: no limit
        limits = []
    return max(1, min([cores, *limits]))
