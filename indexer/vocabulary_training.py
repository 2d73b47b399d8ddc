"""Training of the vocabulary tree (Nistér & Stewénius, CVPR 2006, §3): hierarchical k-means
of a sample of descriptors, one level of the tree at a time.

`train_vocabulary` runs one k-means per node, breadth first, with the engine of
`VocabularyOptions.kmeans` (`viewfinder.indexer.vocabulary_kmeans`), and returns the
`VocabularyTree` of `viewfinder.indexer.vocabulary`; `sample_descriptors` draws the training
sample from per-image descriptor sets.
"""

from __future__ import annotations

import tempfile
import warnings
from contextlib import ExitStack
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from viewfinder.indexer.progress import progress_bar
from viewfinder.indexer.thread_limits import one_thread
from viewfinder.indexer.vocabulary import KMeansEngine, VocabularyOptions, VocabularyTree
from viewfinder.indexer.vocabulary_kmeans import (
    FaissKMeans,
    SplitLevel,
    TaskMap,
    import_kmeans,
    sklearn_kmeans,
)

#: Training descriptors checked for finiteness at a time (bounds the temporary mask).
_CHECK_CHUNK = 1 << 16


def sample_descriptors(
    descriptor_sets: list[np.ndarray], max_count: int, rng: np.random.Generator
) -> np.ndarray:
    """Concatenate `(n_i, 128)` descriptor sets and draw at most `max_count` rows without
    replacement, kept in their order: `(M, 128) float32`, C-contiguous."""
    all_desc = np.concatenate(
        [d for d in descriptor_sets if len(d)] or [np.zeros((0, 128), np.float32)]
    )
    if all_desc.shape[0] > max_count:
        all_desc = all_desc[np.sort(rng.choice(all_desc.shape[0], max_count, replace=False))]
    return np.ascontiguousarray(all_desc, dtype=np.float32)


def train_vocabulary(
    descriptors: np.ndarray,
    options: VocabularyOptions = VocabularyOptions(),
    progress: bool = False,
    map_tasks: TaskMap | None = None,
) -> VocabularyTree:
    """Train a vocabulary tree by recursive k-means on `(N, D) float32` descriptors (at most
    `options.max_training_descriptors` of them, sampled with `options.seed`).

    Each node's descriptors are split into `branching` clusters, breadth first, down to
    `options.depth_for(N)` levels, by the engine of `options.kmeans` (see
    `viewfinder.indexer.vocabulary_kmeans`). Deterministic for a given `options.seed` and
    engine (and, for scikit-learn, OpenMP thread count). The returned tree's options name
    the depth and the engine actually used: `"sklearn"`, with a RuntimeWarning, when
    `"faiss"` is asked for and faiss is not installed. ValueError when the descriptors are
    not finite or fewer than `branching`.

    With `map_tasks` (a process pool of this machine, such as the bulk build's), the
    scikit-learn engine fits each level's small nodes in the pool's processes, which read
    the training descriptors from a temporary `.npy` file; the tree is the same, bit for bit.

    The progress bar counts descriptors: each descriptor advances it by 1/depth per level
    it is clustered at, and by all its remaining levels at once when its node stops
    splitting, so the bar ends at the number of training descriptors.
    """
    if options.branching < 2 or options.depth < 1:
        raise ValueError("branching must be ≥ 2 and depth ≥ 1")
    rng = np.random.default_rng(options.seed)
    x = descriptors
    if x.shape[0] > options.max_training_descriptors:
        x = x[np.sort(rng.choice(x.shape[0], options.max_training_descriptors, replace=False))]
    x = np.ascontiguousarray(x, dtype=np.float32)
    # Checked once here, not by every node's k-means.
    if not all(
        np.isfinite(x[i : i + _CHECK_CHUNK]).all() for i in range(0, x.shape[0], _CHECK_CHUNK)
    ):
        raise ValueError("descriptors must be finite")
    options = replace(options, depth=options.depth_for(x.shape[0]))
    k, depth = options.branching, options.depth
    if x.shape[0] < k:
        raise ValueError(f"need at least {k} descriptors to train a vocabulary, got {x.shape[0]}")
    # A node of fewer than k descriptors cannot be split into k clusters.
    min_split = max(options.min_descriptors_to_split or k + 1, k)

    engine, faiss = options.kmeans, None
    if engine is KMeansEngine.FAISS:
        # Imported here, like scikit-learn: both take seconds to import.
        faiss = import_kmeans(KMeansEngine.FAISS)
        if faiss is None:
            warnings.warn(
                "faiss is not installed: the vocabulary is trained with scikit-learn, "
                "which is much slower (pip install faiss-cpu)",
                RuntimeWarning,
                stacklevel=2,
            )
            engine = KMeansEngine.SKLEARN
    options = replace(options, kmeans=engine)

    bar = progress_bar(
        total=x.shape[0],
        desc=f"vocabulary {k}^{depth} ({engine.value})",
        unit="desc",
        enabled=progress,
        unit_scale=True,
    )
    with ExitStack() as stack:
        stack.callback(bar.close)
        if faiss is not None:
            split_level = stack.enter_context(FaissKMeans(faiss, x, options)).split_level
        else:
            folder = None
            if map_tasks is not None:
                folder = Path(
                    stack.enter_context(
                        tempfile.TemporaryDirectory(prefix="viewfinder-vocabulary-")
                    )
                )
            split_level = sklearn_kmeans(x, options, rng, map_tasks, folder)
            # k-means++'s distances are BLAS products of a few rows: BLAS threads cost more
            # than they save, and give the same bits.
            stack.enter_context(one_thread("blas"))
        centers, children = _grow(x, k, depth, min_split, split_level, bar)
        if abs(bar.total - bar.n) <= 1e-6 * bar.total:  # the sum of the fractions, up to rounding
            bar.n = bar.total
    is_leaf = children[:, 0] < 0
    words = np.full(children.shape[0], -1, np.int32)
    words[is_leaf] = np.arange(int(is_leaf.sum()), dtype=np.int32)
    return VocabularyTree(centers, children, words, options)


def _grow(
    x: np.ndarray, k: int, depth: int, min_split: int, split_level: SplitLevel, bar: Any
) -> tuple[np.ndarray, np.ndarray]:
    """Grow the tree breadth first, one level at a time: `(centers, children)` arrays of
    the layout of `viewfinder.indexer.vocabulary`.

    A level is held as one permutation of the descriptors, node after node, with the
    members per node; node ids are given in breadth-first order, so a level's nodes have
    consecutive ids and children have larger ids than their parent.
    """
    centres: list[np.ndarray] = [x.mean(axis=0, keepdims=True)]
    parents: list[int] = []
    rows: list[np.ndarray] = []
    perm = np.arange(x.shape[0])  # the level's descriptors, node after node
    sizes = np.array([x.shape[0]])  # descriptors per node of the level
    first = 0  # id of the level's first node
    next_id = 1
    for level in range(depth):
        splits = sizes >= min_split
        # Leaves above the maximum depth: all their remaining levels at once.
        bar.update(int(sizes[~splits].sum()) * (depth - level) / depth)
        if not splits.any():
            break
        bounds = np.concatenate([[0], np.cumsum(sizes)]).tolist()
        nodes = np.flatnonzero(splits).tolist()
        members = [perm[bounds[i] : bounds[i + 1]] for i in nodes]
        child_perm = np.empty(int(sizes[splits].sum()), np.int64)
        child_sizes: list[np.ndarray] = []
        offset, level_first = 0, next_id
        results = split_level([first + i for i in nodes], members)
        for i, node_members, (labels, node_centres) in zip(nodes, members, results, strict=True):
            counts = np.bincount(labels, minlength=k)
            child_perm[offset : offset + node_members.size] = node_members[
                np.argsort(labels, kind="stable")
            ]
            offset += node_members.size
            used = np.flatnonzero(counts)  # an empty cluster makes no child
            row = np.full(k, -1, np.int32)
            row[: used.size] = np.arange(next_id, next_id + used.size)
            next_id += used.size
            parents.append(first + i)
            rows.append(row)
            child_sizes.append(counts[used])
            centres.append(np.asarray(node_centres, np.float32)[used])
            bar.update(node_members.size / depth)
        perm, sizes, first = child_perm, np.concatenate(child_sizes), level_first
    children = np.full((next_id, k), -1, np.int32)
    if rows:
        children[parents] = np.stack(rows)
    return np.concatenate(centres).astype(np.float32, copy=False), children
