"""Retrieval and localisation metrics over rankings; pure functions.

A *ranking* is a sequence of image names, best first, already truncated to what the system
returned. Ground truth is given as collections of the same names. Two lists adjust a ranking
before it is scored:

- `junk`: images that are neither rewarded nor punished; they are removed from the ranking,
  as in the Oxford Buildings protocol (Philbin et al., "Object retrieval with large
  vocabularies and fast spatial matching", CVPR 2007).
- `exclude`: images removed from the ranking *and* from the relevant set, typically the
  query itself when it is indexed too.

What remains is the *cleaned ranking*; `R` is the number of relevant images that are not
excluded. A ranking listing the same image twice is a caller's error (`ValueError`).
"""

from __future__ import annotations

from collections.abc import Collection, Iterable, Sequence
from typing import Any

import numpy as np

from viewfinder.service.evaluation.benchmark import Benchmark

NS_SCORE_DEPTH = 4  # places, UKBench counts the group's images among the top 4
HOMOGRAPHY_TOLERANCE_PX = 5.0  # pixels, threshold on the mean corner error (HPatches)


def _cleaned(
    ranking: Sequence[str],
    relevant: Collection[str],
    junk: Iterable[str],
    exclude: Iterable[str],
) -> tuple[list[str], frozenset[str]]:
    """The ranking without junk and excluded images, and the relevant set without excluded
    ones."""
    if len(set(ranking)) != len(ranking):
        seen: set[str] = set()
        for name in ranking:
            if name in seen:
                raise ValueError(f"ranking lists {name!r} more than once")
            seen.add(name)
    junk_set = frozenset(junk)
    exclude_set = frozenset(exclude)
    relevant_set = frozenset(relevant) - exclude_set
    if relevant_set & junk_set:
        raise ValueError(f"{sorted(relevant_set & junk_set)[0]!r} is both relevant and junk")
    dropped = junk_set | exclude_set
    return [name for name in ranking if name not in dropped], relevant_set


def _hits(ranking: Sequence[str], relevant: frozenset[str]) -> np.ndarray:
    """rel(k) for k = 1..K as a (K,) bool array."""
    return np.fromiter((name in relevant for name in ranking), dtype=bool, count=len(ranking))


def average_precision(
    ranking: Sequence[str],
    relevant: Collection[str],
    junk: Iterable[str] = (),
    exclude: Iterable[str] = (),
) -> float:
    """Non-interpolated average precision of one ranking.

    Junk and excluded images are first removed from the ranking (Oxford Buildings protocol,
    Philbin et al., CVPR 2007). Over the cleaned ranking r_1..r_n,

        AP = (1 / R) * sum_{k=1..n} P(k) * rel(k),   P(k) = (1/k) * sum_{i=1..k} rel(i),

    where rel(k) is 1 if r_k is relevant and 0 otherwise, and R is the number of relevant
    images that are not excluded. Relevant images missing from the ranking contribute 0.
    This is the mean of the precision at the rank of each relevant image (Manning, Raghavan
    & Schütze, Introduction to Information Retrieval, 2008, §8.4). It differs slightly from
    the trapezoidal integration of the precision-recall curve done by the Oxford
    `compute_ap` program.

    Raises `ValueError` when no relevant image is left after excluding, when a ranking lists
    an image twice, or when an image is both relevant and junk.
    """
    cleaned, relevant_set = _cleaned(ranking, relevant, junk, exclude)
    if not relevant_set:
        raise ValueError("average precision needs at least one relevant image")
    hits = _hits(cleaned, relevant_set)
    if not hits.any():
        return 0.0
    ranks = np.flatnonzero(hits) + 1  # 1-based ranks of the relevant images
    precision_at_hits = np.arange(1, ranks.size + 1) / ranks
    return float(precision_at_hits.sum() / len(relevant_set))


def precision_at_k(
    ranking: Sequence[str],
    relevant: Collection[str],
    k: int,
    junk: Iterable[str] = (),
    exclude: Iterable[str] = (),
) -> float:
    """Share of the first `k` places of the cleaned ranking holding a relevant image.

    The denominator is `k` even when the cleaned ranking is shorter.
    """
    if k < 1:
        raise ValueError(f"k must be at least 1, got {k}")
    cleaned, relevant_set = _cleaned(ranking, relevant, junk, exclude)
    return float(_hits(cleaned[:k], relevant_set).sum() / k)


def recall_at_k(
    ranking: Sequence[str],
    relevant: Collection[str],
    k: int,
    junk: Iterable[str] = (),
    exclude: Iterable[str] = (),
) -> float:
    """Share of the `R` relevant images found in the first `k` places of the cleaned ranking.

    Raises `ValueError` when no relevant image is left after excluding, or when `k < 1`.
    """
    if k < 1:
        raise ValueError(f"k must be at least 1, got {k}")
    cleaned, relevant_set = _cleaned(ranking, relevant, junk, exclude)
    if not relevant_set:
        raise ValueError("recall needs at least one relevant image")
    return float(_hits(cleaned[:k], relevant_set).sum() / len(relevant_set))


def precision_recall_curve(
    ranking: Sequence[str],
    relevant: Collection[str],
    junk: Iterable[str] = (),
    exclude: Iterable[str] = (),
) -> tuple[np.ndarray, np.ndarray]:
    """Precision and recall after each place of the cleaned ranking.

    Returns `(precision, recall)`, each `(K,) float64` with `K` the length of the cleaned
    ranking: `precision[k-1] = P(k)` and `recall[k-1]` = (relevant among the first k) / R.
    Raises `ValueError` when no relevant image is left after excluding.
    """
    cleaned, relevant_set = _cleaned(ranking, relevant, junk, exclude)
    if not relevant_set:
        raise ValueError("a precision-recall curve needs at least one relevant image")
    found = np.cumsum(_hits(cleaned, relevant_set), dtype=np.float64)
    precision = found / np.arange(1, found.size + 1, dtype=np.float64)
    recall = found / len(relevant_set)
    return precision, recall


def interpolated_precision(
    precision: np.ndarray,
    recall: np.ndarray,
    recall_levels: np.ndarray,
) -> np.ndarray:
    """Interpolated precision p_interp(r) = max { P(k) : recall(k) >= r }, 0 where recall
    never reaches r.

    Manning, Raghavan & Schütze, Introduction to Information Retrieval, 2008, §8.4.
    `precision` `(K,) float` after each place, `recall` `(K,) float` non-decreasing after
    each place, `recall_levels` `(L,) float` in [0, 1] → `(L,) float64`.
    """
    precision = np.asarray(precision, dtype=np.float64)
    recall = np.asarray(recall, dtype=np.float64)
    levels = np.asarray(recall_levels, dtype=np.float64)
    if precision.shape != recall.shape or precision.ndim != 1:
        raise ValueError("precision and recall must be 1-D arrays of the same length")
    if precision.size == 0:
        return np.zeros(levels.shape, dtype=np.float64)
    # Best precision at or after each place, so a level picks the best place reaching it.
    best_from = np.maximum.accumulate(precision[::-1])[::-1]
    first = np.searchsorted(recall, levels - 1e-12, side="left")
    out = np.zeros(levels.shape, dtype=np.float64)
    reached = first < precision.size
    out[reached] = best_from[first[reached]]
    return out


def mean_interpolated_curve(
    curves: Iterable[tuple[np.ndarray, np.ndarray]],
    num_levels: int = 101,
) -> tuple[np.ndarray, np.ndarray]:
    """Mean over queries of the interpolated precision at evenly spaced recall levels.

    `curves` holds per-query `(precision (K,), recall (K,))` from `precision_recall_curve`;
    `num_levels` is the number of recall levels from 0 to 1 inclusive. Returns
    `(precision (num_levels,), recall (num_levels,))` float64; zeros if no curve.
    """
    levels = np.linspace(0.0, 1.0, num_levels)
    rows = [interpolated_precision(p, r, levels) for p, r in curves]
    mean = np.mean(rows, axis=0) if rows else np.zeros_like(levels)
    return mean, levels


def ns_score(ranking: Sequence[str], group: Collection[str]) -> int:
    """Number of the group's images among the first 4 places of the ranking (0 to 4).

    The ranking is the one returned for a query that is itself indexed, the query left in,
    and `group` holds the query and the other views of its object: the UKBench score of
    Nistér & Stewénius, "Scalable recognition with a vocabulary tree", CVPR 2006.
    """
    group_set = frozenset(group)
    return len(group_set.intersection(ranking[:NS_SCORE_DEPTH]))


def corner_error(
    H_est: np.ndarray | None,
    H_true: np.ndarray,
    width: int,
    height: int,
) -> float:
    """Mean distance in pixels between the src image corners mapped by two homographies.

    The corners are the centres of the corner pixels, (0, 0), (w-1, 0), (w-1, h-1) and
    (0, h-1), each mapped as `x_dst ~ H @ (x, y, 1)`; the error is the mean of the four
    Euclidean distances (HPatches homography estimation, Balntas et al., CVPR 2017; DeTone
    et al., SuperPoint, CVPRW 2018).

    `H_est` `(3, 3)` is the estimated dst_from_src, or None when estimation failed; `H_true`
    `(3, 3)` is the ground-truth dst_from_src; `width` and `height` are the src image's size
    in pixels. Returns the error in pixels; `inf` when `H_est` is None or sends a corner to
    infinity.
    """
    if H_est is None:
        return float("inf")
    H_est = np.asarray(H_est, dtype=np.float64)
    H_true = np.asarray(H_true, dtype=np.float64)
    if H_est.shape != (3, 3) or H_true.shape != (3, 3):
        raise ValueError("homographies must be 3x3")
    w, h = float(width - 1), float(height - 1)
    corners = np.array([[0.0, 0.0, 1.0], [w, 0.0, 1.0], [w, h, 1.0], [0.0, h, 1.0]])  # (4, 3)

    def mapped(H: np.ndarray) -> np.ndarray:
        points = corners @ H.T
        with np.errstate(divide="ignore", invalid="ignore"):
            return points[:, :2] / points[:, 2:3]

    distances = np.linalg.norm(mapped(H_est) - mapped(H_true), axis=1)
    if not np.all(np.isfinite(distances)):
        return float("inf")
    return float(distances.mean())


def summarise(
    benchmark: Benchmark, rankings: Sequence[Sequence[str]], qualified: bool = True
) -> dict[str, Any]:
    """Retrieval metrics of one benchmark, averaged over its queries.

    `benchmark` is the ground truth. `rankings` holds one ranking per query, aligned with
    `benchmark.queries` (an empty ranking for a query the system returned nothing for); they
    may hold images of other benchmarks indexed alongside (distractors). `qualified` says
    whether ranking names are `<folder>/<path>` (`Benchmark.qualify`) rather than paths
    relative to the benchmark folder.

    Returns `mAP` (mean `average_precision`), `precision_at_1`, `recall_at_1`,
    `recall_at_5`, `recall_at_10` (means of `precision_at_k` and `recall_at_k`), `ns_score`
    (mean `ns_score` when `benchmark.queries_in_database`, else None) and `num_queries`.
    When queries are in the database each query image is excluded from its own ranking for
    every metric but the N-S score, which counts it.
    """
    if len(rankings) != len(benchmark.queries):
        raise ValueError(
            f"{len(rankings)} rankings for {len(benchmark.queries)} queries of {benchmark.name!r}"
        )
    name = benchmark.qualify if qualified else (lambda path: path)
    ap, p1, r1, r5, r10, ns = [], [], [], [], [], []
    for query, ranking in zip(benchmark.queries, rankings, strict=True):
        relevant = [name(p) for p in query.relevant]
        junk = [name(p) for p in query.junk]
        exclude = [name(query.image)] if benchmark.queries_in_database else []
        ap.append(average_precision(ranking, relevant, junk, exclude))
        p1.append(precision_at_k(ranking, relevant, 1, junk, exclude))
        r1.append(recall_at_k(ranking, relevant, 1, junk, exclude))
        r5.append(recall_at_k(ranking, relevant, 5, junk, exclude))
        r10.append(recall_at_k(ranking, relevant, 10, junk, exclude))
        if benchmark.queries_in_database:
            ns.append(ns_score(ranking, [name(query.image), *relevant]))

    def mean(values: list[float]) -> float:
        return float(np.mean(values)) if values else float("nan")

    return {
        "mAP": mean(ap),
        "precision_at_1": mean(p1),
        "recall_at_1": mean(r1),
        "recall_at_5": mean(r5),
        "recall_at_10": mean(r10),
        "ns_score": mean(ns) if benchmark.queries_in_database else None,
        "num_queries": len(benchmark.queries),
    }


def summarise_homographies(errors: Sequence[float]) -> dict[str, Any]:
    """Localisation metrics over homography pairs from their `corner_error` values.

    A failed estimate has error `inf` (or NaN); it counts in `num_pairs` and as not within.
    Returns `homography_within_5px` (share of pairs with error < 5 px, None without pairs),
    `mean_corner_error_px` (mean over pairs with an estimate, None if none), `num_pairs` and
    `num_failed`.
    """
    values = np.asarray(list(errors), dtype=np.float64)
    estimated = values[np.isfinite(values)]
    num_within = int(np.count_nonzero(estimated < HOMOGRAPHY_TOLERANCE_PX))
    return {
        "homography_within_5px": num_within / values.size if values.size else None,
        "mean_corner_error_px": float(estimated.mean()) if estimated.size else None,
        "num_pairs": int(values.size),
        "num_failed": int(values.size - estimated.size),
    }
