"""The summary table of `viewfinder eval` and `bench scale` (`report_table`), and which
benchmarks get an N-S score."""

from __future__ import annotations

from pathlib import Path

from viewfinder.service.evaluation.benchmark import parse_benchmark
from viewfinder.service.evaluation.evaluate import is_ukbench_style
from viewfinder.service.evaluation.report_table import eval_header, format_table


def metrics(
    mAP: float, ns: float | None = None, within: float | None = None, corner: float | None = None
) -> dict:
    return {
        "mAP": mAP,
        "precision_at_1": 0.5,
        "recall_at_1": 0.1,
        "recall_at_5": 0.4,
        "recall_at_10": 0.75,
        "ns_score": ns,
        "num_queries": 4,
        "homography_within_5px": within,
        "mean_corner_error_px": corner,
    }


TIMING = {"decode_extract": {"p50": 120.04, "p95": 180.5}, "total": {"p50": 150.0, "p95": 231.26}}


def rows(table: str) -> dict[tuple[str, str], list[str]]:
    """`(benchmark, mode) → cells` of the benchmark rows (a blank benchmark repeats the last)."""
    out, name = {}, ""
    lines = table.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("benchmark"))
    for line in lines[start + 2 :]:
        if not line.strip():
            break
        cells = line.split()
        if cells[0] not in ("bow", "verified"):
            name, cells = cells[0], cells[1:]
        out[(name, cells[0])] = cells[1:]
    return out


def test_the_table_holds_the_values_and_ns_only_where_defined() -> None:
    report = {
        "benchmarks": {
            "ukb": {"bow": metrics(0.8123, ns=3.1), "verified": metrics(0.9, ns=3.456)},
            "covers": {"bow": metrics(0.5), "verified": metrics(0.625)},
        },
        "timing_ms": TIMING,
    }
    table = format_table(report)
    header = table.splitlines()[0].split()
    assert header == ["benchmark", "mode", "queries", "mAP", "P@1", "R@10", "N-S"]
    got = rows(table)
    assert got[("ukb", "bow")] == ["4", "0.812", "0.500", "0.750", "3.10"]
    assert got[("ukb", "verified")] == ["4", "0.900", "0.500", "0.750", "3.46"]
    assert got[("covers", "verified")] == ["4", "0.625", "0.500", "0.750", "—"]
    timing = table.splitlines()[-3:]
    assert timing[0].split() == ["stage", "(ms)", "p50", "p95"]
    assert timing[1].split() == ["decode_extract", "120.0", "180.5"]
    assert timing[2].split() == ["total", "150.0", "231.3"]


def test_without_a_ukbench_style_benchmark_there_is_no_ns_column_and_homographies_show() -> None:
    report = {
        "benchmarks": {
            "affine": {"bow": metrics(0.7), "verified": metrics(0.95, within=0.825, corner=2.27)}
        },
        "timing_ms": TIMING,
        "settings": {
            "vocabulary_words": 1000,
            "verify": "ransac",
            "matching": "words",
            "norm": "l2",
            "hamming": True,
        },
        "index": {"images": 48, "backend": "sqlite"},
    }
    table = format_table(report, eval_header)
    assert (
        table.splitlines()[0]
        == "48 images (sqlite), 1000 words, verify ransac, matching words, norm l2, hamming on"
    )
    assert "N-S" not in table
    assert table.splitlines()[1].split()[-3:] == ["H<5px", "corner", "px"]
    got = rows(table)
    assert got[("affine", "verified")] == ["4", "0.950", "0.500", "0.750", "0.825", "2.3"]
    assert got[("affine", "bow")][-2:] == ["—", "—"]


def _benchmark(relevant_per_query: int, in_database: bool) -> dict:
    groups = [[f"g{g}/{i}.jpg" for i in range(relevant_per_query + 1)] for g in range(2)]
    database = [image for group in groups for image in group]
    queries = [
        {"image": image, "relevant": [other for other in group if other != image]}
        for group in groups
        for image in group
    ]
    return {
        "name": "b",
        "database": database,
        "queries": queries,
        "queries_in_database": in_database,
    }


def test_ukbench_style_means_queries_indexed_in_groups_of_four() -> None:
    root = Path("/nonexistent")
    assert is_ukbench_style(parse_benchmark(_benchmark(3, True), root))
    assert not is_ukbench_style(
        parse_benchmark(_benchmark(5, True), root)
    )  # oxford-affine's shape: 6 per scene
    assert not is_ukbench_style(parse_benchmark(_benchmark(1, True), root))
    outside = _benchmark(3, True)
    outside["queries_in_database"] = False
    assert not is_ukbench_style(parse_benchmark(outside, root))
