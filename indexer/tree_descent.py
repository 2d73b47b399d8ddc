"""Greedy descent of a vocabulary tree (Nistér & Stewénius, CVPR 2006) compiled by numba:
each descriptor walks from the root to a leaf, at each inner node going to the child
whose centre is nearest, by `‖c‖² − 2 x·c` (the same criterion as
`viewfinder.indexer.vocabulary.VocabularyTree`'s numpy descent, which gathers every
active descriptor's child centres level by level instead); and `child_distances`, the
same distances to given nodes, which multiple assignment compares among a leaf's siblings.

The loop is compiled with reassociation allowed (`fastmath={"reassoc"}`), so that each
128-dimensional dot product runs in SIMD lanes: a dot product then sums in another order
than numpy's, which moves a distance by an ulp or so, and a descriptor changes leaf only
where two children's distances agree to that precision. The compiled code is cached on
disk (`cache=True`) and releases the GIL. `enabled()` says whether it is used: numba must
be importable and the environment variable `VIEWFINDER_KERNEL` must not be `numpy`. Pure:
arrays in, arrays out.
"""

from __future__ import annotations

import numpy as np

from viewfinder.indexer.kernels import KERNEL_VARIABLE, compiled, enabled

__all__ = ["KERNEL_VARIABLE", "child_distances", "child_distances_numpy", "descend", "enabled"]


def _descend(
    x: np.ndarray,
    centers: np.ndarray,
    center_sq: np.ndarray,
    children: np.ndarray,
    words: np.ndarray,
) -> np.ndarray:
    """`(N,) int32` word of each row of `x` `(N, D) float32`: the greedy descent over
    `centers` `(num_nodes, D) float32` with their squared norms `center_sq`
    `(num_nodes,) float32`, `children` `(num_nodes, k)` (−1 where absent) and `words`
    `(num_nodes,)` (−1 for an inner node). Ties go to the first child, as `argmin` does."""
    n, dim = x.shape
    k = children.shape[1]
    out = np.empty(n, np.int32)
    two = np.float32(2.0)
    for i in range(n):
        row = x[i]
        node = 0
        while words[node] < 0:
            best = np.float32(np.inf)
            choice = -1
            for j in range(k):
                child = children[node, j]
                if child < 0:
                    continue
                centre = centers[child]
                dot = np.float32(0.0)
                for d in range(dim):
                    dot += centre[d] * row[d]
                value = center_sq[child] - two * dot
                if choice < 0 or value < best:
                    best = value
                    choice = child
            if choice < 0:  # an inner node without children: no word below it
                break
            node = choice
        out[i] = words[node]
    return out


def _child_distances(
    x: np.ndarray, centers: np.ndarray, center_sq: np.ndarray, nodes: np.ndarray
) -> np.ndarray:
    """`(N, k) float32`: `‖c‖² − 2 x·c` of row `i` of `x` `(N, D) float32` against the
    centre of each node `nodes[i, j]` `(N, k)` (a node id ≥ 0; the caller masks the others,
    given as any valid id)."""
    n, dim = x.shape
    k = nodes.shape[1]
    out = np.empty((n, k), np.float32)
    two = np.float32(2.0)
    for i in range(n):
        row = x[i]
        for j in range(k):
            node = nodes[i, j]
            centre = centers[node]
            dot = np.float32(0.0)
            for d in range(dim):
                dot += centre[d] * row[d]
            out[i, j] = center_sq[node] - two * dot
    return out


def child_distances_numpy(
    x: np.ndarray, centers: np.ndarray, center_sq: np.ndarray, nodes: np.ndarray
) -> np.ndarray:
    """`_child_distances` by numpy: the nodes' centres gathered, then one product each."""
    return center_sq[nodes] - 2.0 * np.einsum("nkd,nd->nk", centers[nodes], x)


#: The compiled loops: reassociation lets each dot product run in SIMD lanes.
descend = compiled(_descend, fastmath={"reassoc"})
child_distances = compiled(_child_distances, fastmath={"reassoc"})
