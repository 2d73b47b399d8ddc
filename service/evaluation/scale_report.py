"""The measurements and the summary of a `viewfinder bench scale` report: the bytes of each
table of the index, the peak memory, and the one-screen text summary.
"""

from __future__ import annotations

import resource
from typing import Any

from sqlalchemy import LargeBinary, func, select

from viewfinder.service.evaluation.report_table import format_number, format_table
from viewfinder.storage.index_store import IndexStore
from viewfinder.storage.schema import metadata as schema_metadata


# -- sizes and memory -----------------------------------------------------------------------
def table_sizes(store: IndexStore) -> tuple[dict[str, int], str]:
    """Bytes of each table of the index, and how they were measured.

    On SQLite with the `dbstat` virtual table: the pages of each table and of its indexes
    (`"dbstat"`). Otherwise the summed `length()` of each table's blob columns
    (`"blob_lengths"`: payload only, no row overhead, no indexes).
    """
    with store.engine.connect() as conn:
        if conn.dialect.name == "sqlite":
            try:
                pages = conn.exec_driver_sql(
                    "SELECT name, SUM(pgsize) FROM dbstat GROUP BY name"
                ).all()
            except Exception:  # noqa: BLE001 — SQLite built without SQLITE_ENABLE_DBSTAT_VTAB
                pages = None
            if pages is not None:
                owner = dict(
                    conn.exec_driver_sql(
                        "SELECT name, tbl_name FROM sqlite_master WHERE type IN ('table', 'index')"
                    ).all()
                )
                sizes: dict[str, int] = {}
                for name, size in pages:
                    table = owner.get(name, name)
                    sizes[table] = sizes.get(table, 0) + int(size or 0)
                return dict(sorted(sizes.items(), key=lambda kv: -kv[1])), "dbstat"
        sizes = {}
        for table in schema_metadata.sorted_tables:
            blobs = [c for c in table.columns if isinstance(c.type, LargeBinary)]
            if blobs:
                total = sum(
                    int(
                        conn.execute(
                            select(func.coalesce(func.sum(func.length(c)), 0))
                        ).scalar_one()
                    )
                    for c in blobs
                )
                sizes[table.name] = total
        return dict(sorted(sizes.items(), key=lambda kv: -kv[1])), "blob_lengths"


def peak_rss_mb() -> dict[str, float]:
    """Peak resident memory of this process and of its largest finished child, MB."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    return {"self": round(own, 1), "largest_child": round(children, 1)}


# -- the summary ----------------------------------------------------------------------------
def _fmt(value: Any, digits: int = 3) -> str:
    return format_number(value, digits)


def format_summary(report: dict[str, Any]) -> str:
    """A one-screen text summary of `report`: the table of `viewfinder eval`
    (`viewfinder.service.evaluation.report_table`), then sizes, build times and memory."""
    s = report["settings"]
    lines = [
        format_table(
            report,
            lambda r: [
                f"{r['num_images']} images ({r['num_benchmark_images']} benchmark + "
                f"{r['num_distractors']} distractors, seed {s['seed']}), "
                f"{s['vocabulary_words']} words, verify {s['verify']}, matching {s['matching']}"
            ],
        )
    ]
    per = report["bytes_per_image"]
    lines.append(
        f"index {report['index_bytes']['total'] / 2**20:.1f} MiB, "
        f"{per['total'] / 1024:.1f} KiB per image ({report['index_bytes']['method']}): "
        + ", ".join(f"{k} {v / 1024:.1f}" for k, v in per["tables"].items() if v >= 1)
    )
    b = report["build_seconds"]
    if "total" in b:
        d = b["detail"]["distractors"]
        lines.append(
            f"build {b['total']:.0f} s: benchmark images {b['benchmark_images']:.0f} s "
            f"(vocabulary trained: {b['trained_vocabulary']}), "
            f"distractors {b['distractors']:.0f} s "
            f"({_fmt(b['distractor_share'], 2)} of it; pool {d['pool_seconds']:.0f} s, "
            f"{_fmt(d['images_per_s'], 1)} img/s generated and written, of which writing "
            f"{d['write_seconds']:.0f} s, prepare {d['prepare_seconds']:.0f} s)"
            + ("" if b["built_now"] else " — index reused")
        )
    else:
        lines.append("build: index reused (no build record)")
    rss = report["peak_rss_mb"]
    lines.append(f"peak RSS {rss['self']:.0f} MB (largest worker {rss['largest_child']:.0f} MB)")
    return "\n".join(lines)
