"""The text summary of an evaluation report: one row per benchmark and mode, then the
timings per stage. Shared by `viewfinder eval` and `viewfinder bench scale`.

Columns that no benchmark has a value for are left out: the N-S score appears only when a
UKBench-style benchmark was evaluated (`ns_score` not null), the corner error only where
ground-truth homographies exist.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

MODES = ("bow", "verified")
MISSING = "—"


@dataclass(frozen=True)
class Column:
    """One column of the benchmark table."""

    title: str
    key: str  # key of a mode's metrics in the report
    digits: int  # decimals shown
    width: int = 7


COLUMNS = (
    Column("mAP", "mAP", 3),
    Column("P@1", "precision_at_1", 3),
    Column("R@10", "recall_at_10", 3),
    Column("N-S", "ns_score", 2),
    Column("H<5px", "homography_within_5px", 3),
    Column("corner px", "mean_corner_error_px", 1, width=10),
)
#: Columns shown even when every value is null.
ALWAYS = ("mAP", "P@1", "R@10")


def format_number(value: Any, digits: int = 3) -> str:
    """`value` with `digits` decimals, or a dash when it is null (not measured, not defined)."""
    if value is None:
        return MISSING
    number = float(value)
    if number != number or number in (float("inf"), float("-inf")):
        return str(number)
    return f"{number:.{digits}f}"


def table_columns(benchmarks: Mapping[str, Any]) -> list[Column]:
    """The columns shown for the report's `benchmarks`: the always-shown ones and those with a
    value."""

    def any_value(key: str) -> bool:
        return any(
            entry.get(mode, {}).get(key) is not None
            for entry in benchmarks.values()
            for mode in MODES
        )

    return [c for c in COLUMNS if c.title in ALWAYS or any_value(c.key)]


def format_benchmarks(benchmarks: Mapping[str, Any]) -> list[str]:
    """Rows of the report's `benchmarks` (`name → mode → metrics`), with a header row."""
    columns = table_columns(benchmarks)
    width = max([len("benchmark"), *(len(n) for n in benchmarks)])
    header = f"{'benchmark':<{width}}  {'mode':<8} {'queries':>7}" + "".join(
        f" {c.title:>{c.width}}" for c in columns
    )
    lines = [header, "-" * len(header)]
    for name, entry in benchmarks.items():
        for mode in MODES:
            metrics = entry.get(mode)
            if metrics is None:
                continue
            first = name if mode == MODES[0] else ""
            lines.append(
                f"{first:<{width}}  {mode:<8} {metrics.get('num_queries', ''):>7}"
                + "".join(
                    f" {format_number(metrics.get(c.key), c.digits):>{c.width}}" for c in columns
                )
            )
    return lines


def format_timings(timing_ms: Mapping[str, Mapping[str, float]]) -> list[str]:
    """Rows of the report's `timing_ms` (`stage → {p50, p95}`, milliseconds per query)."""
    width = max([len("stage (ms)"), *(len(s) for s in timing_ms)])
    lines = [f"{'stage (ms)':<{width}} {'p50':>8} {'p95':>8}"]
    for stage, values in timing_ms.items():
        lines.append(
            f"{stage:<{width}} {format_number(values.get('p50'), 1):>8} "
            f"{format_number(values.get('p95'), 1):>8}"
        )
    return lines


def format_table(
    report: Mapping[str, Any], header: Callable[[Mapping[str, Any]], list[str]] | None = None
) -> str:
    """The summary of an evaluation report (`viewfinder eval`'s, or `bench scale`'s, which
    holds the same `benchmarks` and `timing_ms`): `header(report)`'s lines when given, the
    benchmark table, a blank line, the timings."""
    lines = header(report) if header else []
    lines += format_benchmarks(report["benchmarks"])
    if report.get("timing_ms"):
        lines += ["", *format_timings(report["timing_ms"])]
    return "\n".join(lines)


def eval_header(report: Mapping[str, Any]) -> list[str]:
    """The first line of `viewfinder eval`'s summary: index size and search settings."""
    s, index = report.get("settings", {}), report.get("index", {})
    parts = []
    if index:
        parts.append(f"{index.get('images')} images ({index.get('backend')})")
    if s:
        parts.append(
            f"{s.get('vocabulary_words')} words, verify {s.get('verify')}, "
            f"matching {s.get('matching')}, norm {s.get('norm')}, "
            f"hamming {'on' if s.get('hamming') else 'off'}"
        )
    return [", ".join(parts)] if parts else []
