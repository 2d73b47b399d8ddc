"""Hand-computed checks of the retrieval and localisation metrics."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from viewfinder.service.evaluation.benchmark import Benchmark, BenchmarkQuery
from viewfinder.service.evaluation.metrics import (
    average_precision,
    corner_error,
    interpolated_precision,
    mean_interpolated_curve,
    ns_score,
    precision_at_k,
    precision_recall_curve,
    recall_at_k,
    summarise,
    summarise_homographies,
)
from viewfinder.service.evaluation.pr_plot import plot_precision_recall

# --- average precision -------------------------------------------------------------------


def test_ap_relevant_non_relevant_relevant() -> None:
    # P(1) = 1 at the first relevant, P(3) = 2/3 at the second.
    assert average_precision(["r1", "n", "r2"], ["r1", "r2"]) == pytest.approx((1 + 2 / 3) / 2)


def test_ap_perfect_and_empty() -> None:
    assert average_precision(["a", "b", "x"], ["a", "b"]) == pytest.approx(1.0)
    assert average_precision([], ["a"]) == 0.0
    assert average_precision(["x", "y"], ["a"]) == 0.0


def test_ap_missing_relevant_counts_zero() -> None:
    # Three relevant, only one retrieved at rank 2: (1/2) / 3.
    assert average_precision(["n", "r1"], ["r1", "r2", "r3"]) == pytest.approx(1 / 6)


def test_ap_junk_is_dropped_before_scoring() -> None:
    # Without junk "j": [n, r1] -> 1/2; junk removed -> [r1] -> 1.
    assert average_precision(["j", "r1"], ["r1"], junk=["j"]) == pytest.approx(1.0)
    assert average_precision(["n", "j", "r1", "r2"], ["r1", "r2"], junk=["j"]) == pytest.approx(
        (1 / 2 + 2 / 3) / 2
    )


def test_ap_exclude_drops_from_ranking_and_relevant() -> None:
    # The query "q" is listed first and also (wrongly) among relevant; excluding it removes both.
    assert average_precision(["q", "n", "r1"], ["r1", "q"], exclude=["q"]) == pytest.approx(1 / 2)
    assert average_precision(["q", "r1", "r2"], ["r1", "r2"], exclude=["q"]) == pytest.approx(1.0)


def test_ap_rejects_misuse() -> None:
    with pytest.raises(ValueError):
        average_precision(["a"], [])
    with pytest.raises(ValueError):
        average_precision(["q"], ["q"], exclude=["q"])
    with pytest.raises(ValueError):
        average_precision(["a", "a"], ["a"])
    with pytest.raises(ValueError):
        average_precision(["a"], ["a"], junk=["a"])


# --- precision, recall, curves -------------------------------------------------------------


def test_precision_and_recall_at_k() -> None:
    ranking = ["n1", "r1", "j", "r2", "n2"]
    relevant = ["r1", "r2", "r3"]
    junk = ["j"]
    # Cleaned ranking: n1 r1 r2 n2.
    assert precision_at_k(ranking, relevant, 1, junk) == 0.0
    assert precision_at_k(ranking, relevant, 2, junk) == pytest.approx(1 / 2)
    assert precision_at_k(ranking, relevant, 3, junk) == pytest.approx(2 / 3)
    assert precision_at_k(ranking, relevant, 10, junk) == pytest.approx(2 / 10)
    assert recall_at_k(ranking, relevant, 1, junk) == 0.0
    assert recall_at_k(ranking, relevant, 2, junk) == pytest.approx(1 / 3)
    assert recall_at_k(ranking, relevant, 5, junk) == pytest.approx(2 / 3)


def test_precision_and_recall_with_exclude() -> None:
    assert precision_at_k(["q", "r1"], ["r1"], 1, exclude=["q"]) == 1.0
    assert recall_at_k(["q", "r1", "n", "r2"], ["r1", "r2"], 1, exclude=["q"]) == pytest.approx(
        1 / 2
    )


def test_k_must_be_positive() -> None:
    with pytest.raises(ValueError):
        precision_at_k(["a"], ["a"], 0)
    with pytest.raises(ValueError):
        recall_at_k(["a"], ["a"], 0)


def test_precision_recall_curve() -> None:
    precision, recall = precision_recall_curve(["r1", "j", "n", "r2"], ["r1", "r2"], junk=["j"])
    np.testing.assert_allclose(precision, [1.0, 1 / 2, 2 / 3])
    np.testing.assert_allclose(recall, [1 / 2, 1 / 2, 1.0])
    assert precision.dtype == np.float64 and recall.shape == (3,)


def test_interpolated_precision_takes_best_precision_at_or_beyond_each_recall() -> None:
    precision = np.array([1.0, 0.5, 2 / 3])
    recall = np.array([0.5, 0.5, 1.0])
    levels = np.array([0.0, 0.5, 0.6, 1.0])
    np.testing.assert_allclose(
        interpolated_precision(precision, recall, levels), [1.0, 1.0, 2 / 3, 2 / 3]
    )
    # Recall stops at 1/2: levels beyond are 0.
    np.testing.assert_allclose(
        interpolated_precision(np.array([0.5]), np.array([0.5]), levels), [0.5, 0.5, 0, 0]
    )
    np.testing.assert_allclose(
        interpolated_precision(np.array([]), np.array([]), levels), [0, 0, 0, 0]
    )


def test_mean_interpolated_curve() -> None:
    perfect = precision_recall_curve(["a"], ["a"])
    missed = precision_recall_curve(["n"], ["a"])
    precision, recall = mean_interpolated_curve([perfect, missed], num_levels=3)
    np.testing.assert_allclose(recall, [0.0, 0.5, 1.0])
    np.testing.assert_allclose(precision, [0.5, 0.5, 0.5])


# --- N-S score ---------------------------------------------------------------------------


def test_ns_score_counts_group_in_top_four_including_query() -> None:
    group = ["q", "a", "b", "c"]
    assert ns_score(["q", "a", "b", "c", "x"], group) == 4
    assert ns_score(["q", "x", "a", "y", "b", "c"], group) == 2
    assert ns_score(["x", "y", "z", "w", "q"], group) == 0
    assert ns_score(["a"], group) == 1


# --- corner error ------------------------------------------------------------------------


def test_corner_error_identity_vs_translation() -> None:
    translation = np.array([[1.0, 0.0, 3.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    assert corner_error(np.eye(3), translation, 640, 480) == pytest.approx(3.0)
    diagonal = np.array([[1.0, 0.0, 3.0], [0.0, 1.0, 4.0], [0.0, 0.0, 1.0]])
    assert corner_error(diagonal, np.eye(3), 100, 50) == pytest.approx(5.0)


def test_corner_error_is_scale_invariant_in_h_and_zero_for_equal() -> None:
    H = np.array([[0.9, 0.1, 5.0], [-0.05, 1.1, -2.0], [1e-4, 2e-4, 1.0]])
    assert corner_error(3.0 * H, H, 320, 240) == pytest.approx(0.0, abs=1e-9)


def test_corner_error_failure_is_infinite() -> None:
    assert corner_error(None, np.eye(3), 10, 10) == math.inf
    # Sends the (0, 0) corner to infinity.
    degenerate = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    assert corner_error(degenerate, np.eye(3), 10, 10) == math.inf


# --- summaries ---------------------------------------------------------------------------


def _benchmark(queries_in_database: bool) -> Benchmark:
    if queries_in_database:
        database = ("a1.jpg", "a2.jpg", "b1.jpg", "b2.jpg")
        queries = (
            BenchmarkQuery("a1.jpg", ("a2.jpg",), (), None),
            BenchmarkQuery("b1.jpg", ("b2.jpg",), (), None),
        )
    else:
        database = ("ref/a.jpg", "ref/b.jpg", "ref/c.jpg")
        queries = (
            BenchmarkQuery("q/a.jpg", ("ref/a.jpg",), ("ref/c.jpg",), None),
            BenchmarkQuery("q/b.jpg", ("ref/b.jpg",), (), (0.0, 0.0, 10.0, 10.0)),
        )
    return Benchmark(
        name="toy",
        root=Path("/data/toy"),
        database=database,
        queries=queries,
        queries_in_database=queries_in_database,
        homographies=(),
    )


def test_summarise_with_qualified_names_and_distractors() -> None:
    benchmark = _benchmark(queries_in_database=False)
    rankings = [
        ["toy/ref/c.jpg", "other/x.jpg", "toy/ref/a.jpg"],  # junk dropped: [x, a] -> AP 1/2
        ["toy/ref/b.jpg", "toy/ref/a.jpg"],  # AP 1
    ]
    summary = summarise(benchmark, rankings)
    assert set(summary) == {
        "mAP",
        "precision_at_1",
        "recall_at_1",
        "recall_at_5",
        "recall_at_10",
        "ns_score",
        "num_queries",
    }
    assert summary["mAP"] == pytest.approx((1 / 2 + 1) / 2)
    assert summary["precision_at_1"] == pytest.approx(1 / 2)
    assert summary["recall_at_1"] == pytest.approx(1 / 2)
    assert summary["recall_at_5"] == pytest.approx(1.0)
    assert summary["recall_at_10"] == pytest.approx(1.0)
    assert summary["ns_score"] is None
    assert summary["num_queries"] == 2


def test_summarise_queries_in_database_excludes_self_but_ns_counts_it() -> None:
    benchmark = _benchmark(queries_in_database=True)
    rankings = [
        ["a1.jpg", "a2.jpg", "b1.jpg"],  # self dropped: AP 1; NS 2
        ["a1.jpg", "b1.jpg", "b2.jpg"],  # self dropped: [a1, b2] -> AP 1/2; NS 2
    ]
    summary = summarise(benchmark, rankings, qualified=False)
    assert summary["mAP"] == pytest.approx(0.75)
    assert summary["precision_at_1"] == pytest.approx(0.5)
    assert summary["ns_score"] == pytest.approx(2.0)


def test_summarise_needs_one_ranking_per_query() -> None:
    with pytest.raises(ValueError):
        summarise(_benchmark(queries_in_database=False), [[]])


def test_summarise_homographies() -> None:
    summary = summarise_homographies([1.0, 3.0, 7.0, math.inf])
    assert summary == {
        "homography_within_5px": pytest.approx(0.5),
        "mean_corner_error_px": pytest.approx(11 / 3),
        "num_pairs": 4,
        "num_failed": 1,
    }
    assert summarise_homographies([math.inf]) == {
        "homography_within_5px": 0.0,
        "mean_corner_error_px": None,
        "num_pairs": 1,
        "num_failed": 1,
    }
    assert summarise_homographies([])["num_pairs"] == 0


# --- plot --------------------------------------------------------------------------------


def test_plot_precision_recall_writes_png(tmp_path: Path) -> None:
    curve = mean_interpolated_curve([precision_recall_curve(["n", "a"], ["a"])])
    out = plot_precision_recall(
        {"toy": curve, "empty": (np.array([]), np.array([]))}, tmp_path / "pr" / "curve.png"
    )
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
