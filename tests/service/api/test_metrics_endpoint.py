"""`GET /metrics` (Prometheus text format) and the JSON access log."""

from __future__ import annotations

import io
import json
import logging
import re
from pathlib import Path

import numpy as np
from demo_index import BuiltIndex
from fastapi.testclient import TestClient
from live_server import running_server
from PIL import Image

from viewfinder.service.api.access_log import access_logger
from viewfinder.service.api.app import create_app
from viewfinder.service.api.settings import Settings
from viewfinder.service.search.visual_index import VisualIndex

STAGES = ("decode_extract", "quantize", "rank", "verify", "total")


def sample(text: str, name: str, **labels: str) -> float:
    """The value of the series `name{labels}` in an exposition (0 when absent)."""
    for line in text.splitlines():
        if line.startswith("#") or not line.startswith(name):
            continue
        series, value = line.rsplit(" ", 1)
        found = dict(re.findall(r'(\w+)="([^"]*)"', series))
        if series.split("{")[0] == name and found == labels:
            return float(value)
    return 0.0


def num_images(built_index: BuiltIndex) -> int:
    with VisualIndex.open(built_index.path) as index:
        return len(index.live_image_ids())


def flat_png() -> bytes:
    """A uniform grey image: decodable, without a single local feature."""
    out = io.BytesIO()
    Image.fromarray(np.full((200, 200), 128, np.uint8)).save(out, "PNG")
    return out.getvalue()


def test_metrics_count_requests_stages_errors_and_index_images(built_index: BuiltIndex) -> None:
    query = built_index.collection.queries[0]
    with TestClient(create_app(Settings(index=str(built_index.path)))) as client:
        before = client.get("/metrics").text
        for _ in range(3):
            response = client.post(
                "/v1/search", files={"file": ("q.jpg", query.path.read_bytes(), "image/jpeg")}
            )
            assert response.status_code == 200
        assert client.get("/v1/images/no/such/image").status_code == 404
        featureless = client.post(
            "/v1/search", files={"file": ("flat.png", flat_png(), "image/png")}
        )
        response = client.get("/metrics")
    # A featureless query is no error: 200 and no results (adding such an image is refused, 422).
    assert featureless.status_code == 200 and featureless.json()["results"] == []
    assert response.status_code == 200 and response.headers["content-type"].startswith("text/plain")
    after = response.text

    def moved(name: str, **labels: str) -> float:
        return sample(after, name, **labels) - sample(before, name, **labels)

    search = {"route": "/v1/search", "method": "POST"}
    assert moved("viewfinder_http_requests_total", status="200", **search) == 4
    assert (
        moved(
            "viewfinder_http_requests_total",
            route="/v1/images/{image_id:path}",
            method="GET",
            status="404",
        )
        == 1
    )
    assert moved("viewfinder_http_request_duration_seconds_count", **search) == 4
    assert moved("viewfinder_errors_total", code="not_found", status="404") == 1
    for stage in STAGES:
        assert moved("viewfinder_search_stage_seconds_count", stage=stage) == 4
    assert moved("viewfinder_search_stage_seconds_sum", stage="total") > 0
    assert sample(after, "viewfinder_index_images") == num_images(built_index)
    assert "/metrics" not in after  # scrapes are not counted as traffic


def test_json_access_log_writes_one_line_per_request(built_index: BuiltIndex) -> None:
    class Lines(logging.Handler):
        def __init__(self) -> None:
            super().__init__()
            self.lines: list[str] = []

        def emit(self, record: logging.LogRecord) -> None:
            self.lines.append(record.getMessage())

    captured = Lines()
    logger = access_logger()
    logger.addHandler(captured)
    try:
        with TestClient(
            create_app(Settings(index=str(built_index.path), access_log="json"))
        ) as client:
            client.get("/healthz")
            client.get("/v1/images/missing")
        with TestClient(create_app(Settings(index=str(built_index.path)))) as client:
            client.get("/healthz")  # not logged: the setting is off by default
    finally:
        logger.removeHandler(captured)
    lines = [json.loads(line) for line in captured.lines]
    assert [(line["path"], line["status"]) for line in lines] == [
        ("/healthz", 200),
        ("/v1/images/missing", 404),
    ]
    assert lines[1]["route"] == "/v1/images/{image_id:path}" and lines[1]["duration_ms"] >= 0
    assert {"time", "method", "client"} <= set(lines[0])


def test_live_server_metrics_and_access_log_after_ten_searches(built_index: BuiltIndex) -> None:
    query = built_index.collection.queries[0].path.read_bytes()
    with (
        running_server(built_index.path, env={"VIEWFINDER_ACCESS_LOG": "json"}) as server,
        server.client() as client,
    ):
        for _ in range(10):
            assert (
                client.post(
                    "/v1/search?verify=ransac", files={"file": ("q.jpg", query, "image/jpeg")}
                ).status_code
                == 200
            )
        text = client.get("/metrics").text
        logged = [json.loads(line) for line in server.output().splitlines() if line.startswith("{")]
    assert [line["route"] for line in logged].count("/v1/search") == 10
    assert all(line["status"] == 200 for line in logged if line["route"] == "/v1/search")
    assert (
        sample(
            text, "viewfinder_http_requests_total", route="/v1/search", method="POST", status="200"
        )
        == 10
    )
    assert sample(text, "viewfinder_search_stage_seconds_count", stage="verify") == 10
    assert sample(text, "viewfinder_index_images") == num_images(built_index)


def test_workers_share_their_counts_in_multiprocess_mode(
    built_index: BuiltIndex, tmp_path: Path
) -> None:
    query = built_index.collection.queries[0].path.read_bytes()
    folder = tmp_path / "prometheus"
    folder.mkdir()
    with running_server(
        built_index.path, workers=2, env={"PROMETHEUS_MULTIPROC_DIR": str(folder)}
    ) as server:
        for _ in range(6):  # a new connection each: uvicorn's workers share the socket
            with server.client() as client:
                assert (
                    client.post(
                        "/v1/search", files={"file": ("q.jpg", query, "image/jpeg")}
                    ).status_code
                    == 200
                )
        with server.client() as client:
            texts = [client.get("/metrics").text for _ in range(3)]
    for text in texts:  # whichever worker answers, it reports all of them
        assert (
            sample(
                text,
                "viewfinder_http_requests_total",
                route="/v1/search",
                method="POST",
                status="200",
            )
            == 6
        )
    assert len(list(folder.glob("*.db"))) >= 2
