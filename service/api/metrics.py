"""Prometheus metrics of the HTTP service: `GET /metrics` (`install_metrics`).

Every name starts with `viewfinder_`:

- `viewfinder_http_requests_total{route, method, status}` — requests answered, by route
  template (`/v1/images/{image_id:path}`, not the id itself; `unmatched` for unknown paths);
- `viewfinder_http_request_duration_seconds{route, method}` — histogram of the time to answer;
- `viewfinder_search_stage_seconds{stage}` — histogram per search stage, from the `timing_ms`
  of each answered `POST /v1/search` (decode_extract, quantize, rank, verify, total);
- `viewfinder_errors_total{code, status}` — error responses by their `error.code`;
- `viewfinder_index_images` — images in the index, read when scraped (absent while the
  index is not ready).

One process keeps its own counts. With several workers (`--workers N`) set
`PROMETHEUS_MULTIPROC_DIR` to an empty folder the workers share, before the server starts:
each worker then writes its counts there and any worker's `/metrics` answers for all of
them (prometheus-client's multiprocess mode). Without it each worker reports its own.

The figures are taken from the responses as they leave the application, by an ASGI
middleware placed outside every other, so rejected requests (401, 413, 503…) are counted
as well.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterator
from typing import Any

from fastapi import FastAPI, Request
from fastapi.responses import Response
from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Histogram,
    generate_latest,
)
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.multiprocess import MultiProcessCollector
from prometheus_client.registry import Collector
from starlette.types import Message, Receive, Scope, Send

from viewfinder.service.api.asgi import HttpMiddleware
from viewfinder.service.search.query import STAGES

PREFIX = "viewfinder_"
METRICS_PATH = "/metrics"
SEARCH_ROUTE = "/v1/search"
#: Environment variable of prometheus-client's multiprocess mode (a folder shared by workers).
MULTIPROCESS_ENV = "PROMETHEUS_MULTIPROC_DIR"
#: Bucket bounds of the request and stage histograms, seconds (1 ms to 30 s).
LATENCY_BUCKETS = (
    0.001,
    0.0025,
    0.005,
    0.01,
    0.025,
    0.05,
    0.1,
    0.25,
    0.5,
    1.0,
    2.5,
    5.0,
    10.0,
    30.0,
)
#: Largest response body read for its error code or timings, bytes (the JSON ones are small).
MAX_OBSERVED_BODY = 1 << 20
UNMATCHED_ROUTE = "unmatched"


# The metrics live in a registry of their own, created once per process: several apps of
# one process (tests, embedding) add to the same series.
REGISTRY = CollectorRegistry(auto_describe=True)
REQUESTS = Counter(
    f"{PREFIX}http_requests_total",
    "HTTP requests answered, by route template, method and status.",
    ("route", "method", "status"),
    registry=REGISTRY,
)
REQUEST_SECONDS = Histogram(
    f"{PREFIX}http_request_duration_seconds",
    "Time to answer an HTTP request, seconds.",
    ("route", "method"),
    buckets=LATENCY_BUCKETS,
    registry=REGISTRY,
)
SEARCH_STAGE_SECONDS = Histogram(
    f"{PREFIX}search_stage_seconds",
    "Time of each stage of an answered search (its timing_ms), seconds.",
    ("stage",),
    buckets=LATENCY_BUCKETS,
    registry=REGISTRY,
)
ERRORS = Counter(
    f"{PREFIX}errors_total",
    "Error responses, by error code and status.",
    ("code", "status"),
    registry=REGISTRY,
)


class IndexImagesCollector(Collector):
    """`viewfinder_index_images`, counted in the open index when scraped."""

    def __init__(self, count: Callable[[], int | None]) -> None:
        self._count = count

    def collect(self) -> Iterator[GaugeMetricFamily]:
        value = self._count()
        if value is not None:
            yield GaugeMetricFamily(
                f"{PREFIX}index_images", "Images in the index (live ones).", value=value
            )


def route_template(scope: Scope) -> str:
    """The path template of the route that answered (`/v1/images/{image_id:path}`), which keeps
    the label set small; `unmatched` when no route matched."""
    route = scope.get("route")
    path = getattr(route, "path", None)
    return path if isinstance(path, str) else UNMATCHED_ROUTE


def record(route: str, method: str, status: int, seconds: float, body: bytes | None) -> None:
    """Count one answered request; `body` (JSON, when kept) gives its error code or its
    search timings."""
    REQUESTS.labels(route, method, str(status)).inc()
    REQUEST_SECONDS.labels(route, method).observe(seconds)
    payload = _json(body)
    if status >= 400:
        error = payload.get("error") if isinstance(payload, dict) else None
        code = error.get("code") if isinstance(error, dict) else None
        ERRORS.labels(str(code) if isinstance(code, str) else "unknown", str(status)).inc()
    elif route == SEARCH_ROUTE and isinstance(payload, dict):
        timing = payload.get("timing_ms")
        if isinstance(timing, dict):
            for stage in STAGES:
                value = timing.get(stage)
                if isinstance(value, (int, float)):
                    SEARCH_STAGE_SECONDS.labels(stage).observe(float(value) / 1e3)


def _json(body: bytes | None) -> Any:
    if not body:
        return None
    try:
        return json.loads(body)
    except ValueError:
        return None


class MetricsMiddleware(HttpMiddleware):
    """Pure ASGI middleware that times each HTTP request and `record`s its outcome."""

    async def handle(self, scope: Scope, receive: Receive, send: Send) -> None:
        start = time.perf_counter()
        status = 500  # an exception before any response: what the client sees
        body = bytearray()
        keep = False

        async def observed(message: Message) -> None:
            nonlocal status, keep
            if message["type"] == "http.response.start":
                status = int(message["status"])
                headers = dict(message.get("headers") or [])
                is_json = headers.get(b"content-type", b"").startswith(b"application/json")
                keep = is_json and (status >= 400 or scope.get("path") == SEARCH_ROUTE)
            elif message["type"] == "http.response.body" and keep and len(body) < MAX_OBSERVED_BODY:
                body.extend(message.get("body", b""))
            await send(message)

        try:
            await self.app(scope, receive, observed)
        finally:
            route = route_template(scope)
            if route != METRICS_PATH:  # scrapes are not traffic
                record(
                    route,
                    scope.get("method", ""),
                    status,
                    time.perf_counter() - start,
                    bytes(body) if keep else None,
                )


def exposition(index_images: Callable[[], int | None]) -> bytes:
    """The text exposition of the metrics: this process's, or every worker's in
    multiprocess mode, plus the index gauge."""
    registry = CollectorRegistry()
    if os.environ.get(MULTIPROCESS_ENV):
        MultiProcessCollector(registry)
    else:
        registry.register(_Forward(REGISTRY))
    registry.register(IndexImagesCollector(index_images))
    return generate_latest(registry)


class _Forward(Collector):
    """The metrics of another registry, so one exposition holds them and the gauge."""

    def __init__(self, source: CollectorRegistry) -> None:
        self._source = source

    def collect(self) -> Iterator[Any]:
        return iter(self._source.collect())


def install_metrics(app: FastAPI) -> None:
    """Serve `GET /metrics` and count every request of `app`; call after the other
    middleware so that this one sees every answer."""

    def index_images(request: Request) -> Callable[[], int | None]:
        def count() -> int | None:
            gate = getattr(request.app.state, "gate", None)
            if gate is None or not gate.ready:
                return None
            try:
                return int(gate.index().store.count_images())
            except Exception:  # noqa: BLE001 — a scrape must answer even when the database does not
                return None

        return count

    @app.get(METRICS_PATH, include_in_schema=False)
    def metrics(request: Request) -> Response:
        return Response(exposition(index_images(request)), media_type=CONTENT_TYPE_LATEST)

    app.add_middleware(MetricsMiddleware)
