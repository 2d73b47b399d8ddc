"""Tentative correspondences by nearest-neighbour matching of descriptor codes.

Shared-word matching (`viewfinder.service.search.matching`) misses every true pair whose
two descriptors fell into different leaves of a fine vocabulary, which is most of them when
the query is blurred or small. Here a pair is formed the way Lowe (IJCV 2004, §7.1)
forms it, on the compact codes of `viewfinder.indexer.descriptor_code`:

- both keypoints lie in the same *cell*, the subtree of the vocabulary at a coarse level
  (level 2 of a k = 10 tree: 100 cells), which is what makes matching against a whole
  shortlist affordable; a query feature is looked up in its own cell and in the next
  nearest one (multiple assignment, Jégou, Douze & Schmid, ECCV 2008), since a true pair
  often straddles a cell boundary;
- the pair is a mutual nearest neighbour: the database feature is the query feature's
  nearest among that database image's features in the cell, and the query feature is the
  database feature's nearest among the query's features in the cell;
- it passes the ratio test from the database feature's side: its nearest query
  feature is closer than `ratio` times the second nearest.

Every shortlisted image is matched in one pass: for each cell, one matrix product
between the query's codes and the codes of all candidates in that cell, whose nearest and
second-nearest rows and mutual test are then found by a loop compiled by numba (`nogil`)
when `hamming_kernel.enabled()`, by numpy reductions otherwise: the same pairs, by the same
floating operations.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from viewfinder.service.search import hamming_kernel


@dataclass(frozen=True)
class DescriptorMatchingOptions:
    """Options of `match_descriptors`."""

    # Level of the vocabulary tree whose subtrees are the cells; 0 matches across all.
    cell_level: int = 2
    # Lowe's ratio: nearest / second-nearest distance must be below this; 1.
    ratio: float = 0.85
    # Cells each query feature is searched in: its own plus the nearest others (1 = own only).
    query_cells: int = 2

    def __post_init__(self) -> None:
        if self.cell_level < 0:
            raise ValueError(f"cell_level must be >= 0, got {self.cell_level}")
        if not 0.0 < self.ratio <= 1.0:
            raise ValueError(f"ratio must be in (0, 1], got {self.ratio}")
        if self.query_cells < 1:
            raise ValueError(f"query_cells must be >= 1, got {self.query_cells}")


def _empty() -> np.ndarray:
    return np.empty((0, 2), np.int32)


def match_descriptors(
    query_cells: np.ndarray,
    query_codes: np.ndarray,
    candidates: Sequence[tuple[np.ndarray, np.ndarray]],
    options: DescriptorMatchingOptions = DescriptorMatchingOptions(),
    decode: Callable[[np.ndarray], np.ndarray] | None = None,
) -> list[np.ndarray]:
    """Match the query's features against each candidate image's features.

    `query_cells` `(N,)` integer is the cell of each query feature, or `(N, a)` the `a` cells
    each query feature is searched in (multiple assignment, Jégou, Douze & Schmid, ECCV 2008
    §3.3); `query_codes` `(N, d)` is the code of each query feature, as
    `DescriptorCode.decode` gives it. `candidates` holds, per database image,
    `(cells (M_j,), codes (M_j, d))` decoded likewise, or with `(M_j, w)` stored codes when
    `decode` is given. Of `options` only `ratio` is read here: `cell_level` and
    `query_cells` are applied by the caller, which chooses the cells (see
    `viewfinder.indexer.vocabulary.VocabularyTree.assign_cells`). `decode(codes)` gives
    `(M, w)` stored codes decoded, a new `(M, d)` array (`DescriptorCode.decode`): all
    candidates' codes are then gathered in cell order as stored (a few bytes per feature),
    and each cell's are decoded when it is matched, while they stay in cache.

    Returns, per candidate, `(K_j, 2) int32` rows `(query_index, db_index)`, one-to-one (a
    query feature found in several cells keeps its closest pair), ordered by database index.
    """
    query_cells = np.asarray(query_cells)
    if query_cells.ndim == 1:
        query_cells = query_cells[:, None]
    num_query = query_cells.shape[0]
    out = [_empty() for _ in candidates]
    sizes = np.array([len(c) for c, _ in candidates], np.int64)
    if num_query == 0 or sizes.sum() == 0:
        return out
    # One row per (query feature, cell it is searched in).
    row_cells = query_cells.ravel()
    row_feature = np.repeat(np.arange(num_query), query_cells.shape[1])
    db_cells = np.concatenate([np.asarray(c).ravel() for c, _ in candidates])
    db_codes = np.concatenate([np.asarray(x).reshape(len(c), -1) for c, x in candidates if len(c)])
    db_owner = np.repeat(np.arange(len(candidates)), sizes)
    db_local = np.arange(db_cells.size) - np.repeat(np.cumsum(sizes) - sizes, sizes)
    # By cell, then by candidate: the candidates are concatenated in order, so a stable
    # sort by cell alone keeps each cell's columns grouped by candidate.
    d_order = _stable_order(db_cells)
    q_order = _stable_order(row_cells)
    # Rows and columns gathered once in cell order, so that each cell is a slice (a cell's
    # columns are decoded when it is matched).
    q_feature = row_feature[q_order]
    q_rows = np.asarray(query_codes, np.float32)[q_feature]
    q_sq = np.einsum("nd,nd->n", q_rows, q_rows)
    d_stored = np.take(db_codes, d_order, axis=0)  # rows copied whole, unlike `[d_order]`
    d_owner = db_owner[d_order]

    q_sorted, d_sorted = row_cells[q_order], db_cells[d_order]
    # The cells both sides have, as slices of the sorted rows and columns.
    q_lo = np.flatnonzero(np.r_[True, q_sorted[1:] != q_sorted[:-1]])
    q_hi = np.r_[q_lo[1:], q_sorted.size]
    cells = q_sorted[q_lo]
    d_lo, d_hi = np.searchsorted(d_sorted, cells), np.searchsorted(d_sorted, cells, "right")
    shared = d_hi > d_lo
    q_lo, q_hi, d_lo, d_hi = q_lo[shared], q_hi[shared], d_lo[shared], d_hi[shared]
    ratio_sq = np.float32(options.ratio**2)
    found_q, found_d, found_dist = [], [], []
    compiled = hamming_kernel.enabled()
    for a, b, c, e in zip(q_lo.tolist(), q_hi.tolist(), d_lo.tolist(), d_hi.tolist(), strict=True):
        if b - a < 2:  # no second neighbour: the ratio test cannot pass
            continue
        # A new array either way, scaled in place: the columns carry −2× their codes, so
        # that a product gives −2 q·d directly.
        stored = d_stored[c:e]
        block = np.asarray(decode(stored), np.float32) if decode else stored.astype(np.float32)
        column_sq = np.einsum("nd,nd->n", block, block)
        block *= -2.0
        if compiled:
            keep, nearest, best = _cell_pairs(
                q_rows[a:b] @ block.T, q_sq[a:b], column_sq, d_owner[c:e], ratio_sq
            )
        else:
            keep, nearest, best = _cell_pairs_numpy(
                block @ q_rows[a:b].T, q_sq[a:b], column_sq, d_owner[c:e], ratio_sq
            )
        found_q.append(q_feature[a + nearest])
        found_d.append(d_order[c + keep])
        found_dist.append(best)
    if not found_q:
        return out
    fq, fd, fdist = np.concatenate(found_q), np.concatenate(found_d), np.concatenate(found_dist)
    # A query feature searched in several cells (or tied) keeps its closest pair per candidate.
    pair_of = db_owner[fd] * np.int64(num_query) + fq  # (candidate, query feature)
    order = np.lexsort((fdist, pair_of))
    fq, fd, pair_of = fq[order], fd[order], pair_of[order]
    first = np.r_[True, pair_of[1:] != pair_of[:-1]]
    fq, fd = fq[first], fd[first]
    # By candidate, then by database index: the columns' order, in which each is unique.
    order = np.argsort(fd)
    fq, fd = fq[order], fd[order]
    owners = db_owner[fd]
    pairs = np.stack([fq, db_local[fd]], axis=1).astype(np.int32)
    bounds = np.searchsorted(owners, np.arange(len(candidates) + 1)).tolist()
    for j in range(len(candidates)):
        s, t = bounds[j], bounds[j + 1]
        if t > s:
            out[j] = pairs[s:t]
    return out


def _stable_order(cells: np.ndarray) -> np.ndarray:
    """`np.argsort(cells, kind="stable")`; of cells under 2¹⁶ (a coarse level's), sorted
    as 16-bit integers, which numpy's stable sort orders by radix, in linear time."""
    cells = np.asarray(cells)
    if cells.size and 0 <= cells.min() and cells.max() < 1 << 16:
        cells = cells.astype(np.uint16)
    return np.argsort(cells, kind="stable")


def _cell_pairs_numpy(
    dist: np.ndarray, row_sq: np.ndarray, column_sq: np.ndarray, owner: np.ndarray, ratio_sq
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pairs of one cell: `dist` `(t, n) float32` is −2 d·q of its `t` database columns
    (grouped by `owner`, their candidate) against its `n` query rows, `row_sq` `(n,)` and
    `column_sq` `(t,)` the squared norms. Returns the columns kept `(K,)`, their nearest row
    `(K,)` and squared distance `(K,) float32`: the column's nearest row passes the ratio
    test against its second nearest, and no column of the same candidate is nearer to that
    row. One row per db column, so that the reductions run along contiguous memory."""
    dist += row_sq[None, :]
    nearest = np.argmin(dist, axis=1)  # query row nearest to each db column
    columns = np.arange(dist.shape[0])
    best = dist[columns, nearest]
    dist[columns, nearest] = np.inf
    second = dist.min(axis=1)
    dist[columns, nearest] = best
    best = best + column_sq  # squared distances
    passes = best < ratio_sq * (second + column_sq)
    # Nearest db column of each query row within each candidate.
    dist += column_sq[:, None]
    change = owner[1:] != owner[:-1]
    starts = np.flatnonzero(np.r_[True, change])
    row_min = np.minimum.reduceat(dist, starts, axis=0)  # (segments, n)
    segment = np.cumsum(np.r_[False, change])
    mutual = best <= row_min[segment, nearest]
    keep = np.flatnonzero(passes & mutual)
    return keep, nearest[keep], best[keep]


@hamming_kernel.jit
def _cell_pairs(
    dist: np.ndarray, row_sq: np.ndarray, column_sq: np.ndarray, owner: np.ndarray, ratio_sq
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`_cell_pairs_numpy` compiled, over the transposed block: `dist` `(n, t)`, one row
    per query row, so that each column's nearest and second nearest are updated for all
    columns at once along contiguous memory; the mutual test then reads only the rows that
    are some passing column's nearest. The same floating operations in the same order."""
    n, t = dist.shape
    inf = np.float32(np.inf)
    best = np.full(t, inf, np.float32)
    second = np.full(t, inf, np.float32)
    nearest = np.zeros(t, np.int32)
    for r in range(n):
        add = row_sq[r]
        row = dist[r]
        for c in range(t):
            v = row[c] + add
            b = best[c]
            closer = v < b
            other = b if closer else v
            s = second[c]
            second[c] = other if other < s else s
            best[c] = v if closer else b
            nearest[c] = np.int32(r) if closer else nearest[c]
    passes = np.empty(t, np.bool_)
    for c in range(t):
        total = best[c] + column_sq[c]
        passes[c] = total < ratio_sq * (second[c] + column_sq[c])
        best[c] = total
    keep = np.empty(t, np.int64)
    k = 0
    start = 0
    while start < t:
        end = start + 1
        while end < t and owner[end] == owner[start]:
            end += 1
        for c in range(start, end):
            if passes[c]:
                r = nearest[c]
                mutual = True
                for other_column in range(start, end):
                    if (dist[r, other_column] + row_sq[r]) + column_sq[other_column] < best[c]:
                        mutual = False
                        break
                if mutual:
                    keep[k] = c
                    k += 1
        start = end
    keep = keep[:k]
    return keep, nearest[keep].astype(np.int64), best[keep]
