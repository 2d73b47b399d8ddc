#!/usr/bin/env python
"""Precision@1 and request latency of a running Viewfinder server, measured over HTTP.

Sends every query photo of a benchmark (see shared/benchmarks/README.md for the format) to
`POST /v1/search` and checks the first hit against the query's relevant images. The index
served must hold the benchmark's database images under ids `<id-prefix><path>`: the index
made by `viewfinder eval` names them `<benchmark name>/<path>` (the default prefix); for an
index built with `viewfinder build` on the benchmark folder itself, pass `--id-prefix ''`.

    python benchmarks/http_search.py --url http://127.0.0.1:8000 \\
        shared/benchmarks/smvs-dvd/benchmark.json

Prints a progress line per 50 queries and, last, one JSON line with the results.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx


def percentile(values: list[float], q: float) -> float:
    """The q-th percentile (0–100) by linear interpolation between closest ranks."""
    if not values:
        return float("nan")
    ordered = sorted(values)
    position = (len(ordered) - 1) * q / 100.0
    low = int(position)
    high = min(low + 1, len(ordered) - 1)
    return ordered[low] + (ordered[high] - ordered[low]) * (position - low)


def load_queries(benchmark_path: Path, id_prefix: str | None) -> tuple[str, list[dict]]:
    benchmark_path = (
        benchmark_path / "benchmark.json" if benchmark_path.is_dir() else benchmark_path
    )
    spec = json.loads(benchmark_path.read_text())
    prefix = f"{spec['name']}/" if id_prefix is None else id_prefix
    root = benchmark_path.parent
    queries = []
    for q in spec["queries"]:
        queries.append(
            {
                "path": root / q["image"],
                "self": prefix + q["image"] if spec.get("queries_in_database") else None,
                "relevant": {prefix + r for r in q["relevant"]},
                "junk": {prefix + j for j in q.get("junk", [])},
                "roi": q.get("roi"),
            }
        )
    return spec["name"], queries


def run_query(client: httpx.Client, query: dict, params: dict[str, str]) -> dict:
    data = query["path"].read_bytes()
    request_params = dict(params)
    if query["roi"]:
        request_params["roi"] = ",".join(str(v) for v in query["roi"])
    start = time.perf_counter()
    response = client.post(
        "/v1/search", params=request_params, files={"file": (query["path"].name, data)}
    )
    latency_ms = (time.perf_counter() - start) * 1e3
    if response.status_code != 200:
        return {
            "ok": False,
            "status": response.status_code,
            "latency_ms": latency_ms,
            "error": response.text[:200],
        }
    body = response.json()
    ranked = [
        r["image_id"]
        for r in body["results"]
        if r["image_id"] not in query["junk"] and r["image_id"] != query["self"]
    ]
    return {
        "ok": True,
        "status": 200,
        "latency_ms": latency_ms,
        "hit": bool(ranked) and ranked[0] in query["relevant"],
        "server_ms": body["timing_ms"].get("total", float("nan")),
        "verified_first": bool(body["results"]) and body["results"][0]["polygon"] is not None,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("benchmark", type=Path, help="benchmark.json (or its folder)")
    parser.add_argument("--url", default="http://127.0.0.1:8000", help="server base URL")
    parser.add_argument(
        "--id-prefix", default=None, help="prefix of the database image ids (default: '<name>/')"
    )
    parser.add_argument("--top-k", type=int, default=10, help="hits asked for per query")
    parser.add_argument("--verify", default="ransac", choices=("none", "ransac", "hough"))
    parser.add_argument("--concurrency", type=int, default=1, help="requests in flight at once")
    parser.add_argument("--limit", type=int, default=0, help="only the first N queries (0 = all)")
    parser.add_argument("--warmup", type=int, default=3, help="untimed requests sent first")
    parser.add_argument(
        "--api-key", default=None, help="sent as a Bearer token when searches need one"
    )
    args = parser.parse_args(argv)

    name, queries = load_queries(args.benchmark, args.id_prefix)
    if args.limit:
        queries = queries[: args.limit]
    params = {"top_k": str(args.top_k), "verify": args.verify}
    headers = {"Authorization": f"Bearer {args.api_key}"} if args.api_key else {}
    limits = httpx.Limits(
        max_connections=args.concurrency, max_keepalive_connections=args.concurrency
    )
    with httpx.Client(base_url=args.url, timeout=120.0, headers=headers, limits=limits) as client:
        stats = client.get("/v1/stats").raise_for_status().json()
        for query in queries[: args.warmup]:
            run_query(client, query, params)
        started = time.perf_counter()
        results: list[dict] = []
        with ThreadPoolExecutor(max_workers=args.concurrency) as pool:
            for i, result in enumerate(
                pool.map(lambda q: run_query(client, q, params), queries), start=1
            ):
                results.append(result)
                if i % 50 == 0 or i == len(queries):
                    hits = sum(r.get("hit", False) for r in results)
                    print(f"{i}/{len(queries)} queries, P@1 so far {hits / i:.3f}", file=sys.stderr)
        wall_s = time.perf_counter() - started

    latencies = [r["latency_ms"] for r in results]
    server = [r["server_ms"] for r in results if r["ok"]]
    summary = {
        "benchmark": name,
        "url": args.url,
        "verify": args.verify,
        "concurrency": args.concurrency,
        "index_images": stats["images"],
        "queries": len(results),
        "errors": sum(not r["ok"] for r in results),
        "precision_at_1": sum(r.get("hit", False) for r in results) / max(len(results), 1),
        "first_hit_verified": sum(r.get("verified_first", False) for r in results)
        / max(len(results), 1),
        "latency_ms": {
            "p50": percentile(latencies, 50),
            "p95": percentile(latencies, 95),
            "p99": percentile(latencies, 99),
            "mean": statistics.fmean(latencies) if latencies else None,
            "max": max(latencies, default=None),
        },
        "server_total_ms_p50": percentile(server, 50),
        "throughput_qps": len(results) / wall_s if wall_s > 0 else None,
    }
    print(json.dumps(summary))
    return 0 if summary["errors"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
