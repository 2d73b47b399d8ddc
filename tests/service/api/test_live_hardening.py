"""A real `viewfinder serve` (uvicorn on loopback) under hostile use: generated ids are
addressable through a real HTTP client, a server fault leaves the connection usable, an
unauthenticated upload is refused before its body is sent, and a Schemathesis run of every
check over the OpenAPI document finds nothing."""

from __future__ import annotations

import http.client
import json
import random
import sqlite3
import subprocess
import sys
from pathlib import Path
from urllib.parse import quote, urlsplit

import pytest
from demo_index import BuiltIndex, copy_index
from live_server import running_server

from viewfinder.storage.catalogue import image_id_problem

KEY = "live-hardening-key"
#: Pieces of generated ids: what URLs treat specially, Unicode, and names that look like routes.
PIECES = [
    "a",
    "B",
    "7",
    "é",
    "📷",
    "日本",
    " ",
    "-",
    "_",
    ".",
    "..",
    "%",
    "%2F",
    "?",
    "#",
    "&",
    "+",
    "=",
    ";",
    "@",
    "(1)",
    "[x]",
    "'",
    "~",
    "!",
    "$",
    ",",
    "thumbnail",
    "images",
    "v1",
    "\\",
    "\x00",
    "\x7f",
    "\u2028",
]


def generated_ids(count: int, seed: int = 20240601) -> list[str]:
    """`count` ids of 1–4 `/`-separated segments made of `PIECES`, seeded."""
    rng = random.Random(seed)
    ids = []
    for _ in range(count):
        segments = [
            "".join(rng.choices(PIECES, k=rng.randint(1, 4))) for _ in range(rng.randint(1, 4))
        ]
        ids.append("/".join(segments))
    return ids + [".", "..", "a/../b", "a//b", "x/thumbnail", "é" * 1024, "📷" * 1024]


def test_every_accepted_id_can_be_fetched_searched_thumbnailed_and_deleted(
    index_copy: str, built_index: BuiltIndex
) -> None:
    photo = (built_index.collection.images_dir / "coins.jpg").read_bytes()
    with (
        running_server(Path(index_copy) if "://" not in index_copy else index_copy) as server,
        server.client() as client,
    ):
        accepted = []
        for image_id in generated_ids(40):
            added = client.post(
                "/v1/images", files={"file": ("p.jpg", photo)}, data={"image_id": image_id}
            )
            problem = image_id_problem(image_id)
            if problem is not None:
                assert (
                    added.status_code == 422
                    and added.json()["error"]["message"] == f"image_id: {problem}"
                )
                continue
            assert added.status_code == 201, (image_id, added.text)
            assert added.json()["image_id"] == image_id
            accepted.append(image_id)
        assert len(accepted) >= 15
        hits = {
            h["image_id"]: h
            for h in client.post(
                "/v1/search", params={"top_k": 100}, files={"file": ("q.jpg", photo)}
            ).json()["results"]
        }
        for image_id in accepted:
            for url in (
                f"/v1/images/{quote(image_id, safe='/')}",
                f"/v1/images/{quote(image_id, safe='')}",
            ):
                record = client.get(url)
                assert record.status_code == 200 and record.json()["image_id"] == image_id, (
                    image_id,
                    url,
                )
            assert hits[image_id]["num_inliers"] > 0
            thumbnail = client.get(hits[image_id]["thumbnail_url"])
            assert (
                thumbnail.status_code == 200 and thumbnail.headers["content-type"] == "image/jpeg"
            ), image_id
            assert client.delete(f"/v1/images/{quote(image_id, safe='/')}").status_code == 204, (
                image_id
            )
            assert client.get(f"/v1/images/{quote(image_id, safe='')}").status_code == 404


def _connection(url: str) -> http.client.HTTPConnection:
    parts = urlsplit(url)
    return http.client.HTTPConnection(parts.hostname, parts.port, timeout=30)


def test_a_server_fault_is_a_clean_500_and_the_connection_stays_open(
    built_index: BuiltIndex, tmp_path: Path
) -> None:
    index = copy_index(built_index.path, tmp_path / "index")
    with running_server(index) as server:
        with sqlite3.connect(index) as damage:  # a damaged index: one table gone
            damage.execute("DROP TABLE thumbnails")
        conn = _connection(server.url)
        conn.request("GET", "/v1/images/coins.jpg/thumbnail")
        response = conn.getresponse()
        body = json.loads(response.read())
        assert response.status == 500 and body == {
            "error": {"code": "internal_error", "message": "internal server error"}
        }
        assert (response.getheader("connection") or "").lower() != "close"
        socket = conn.sock
        conn.request("GET", "/v1/stats")
        again = conn.getresponse()
        assert again.status == 200 and json.loads(again.read())["images"] > 0
        assert conn.sock is socket  # the same connection carried the next request
        conn.close()
        assert "no such table" in server.output()  # the traceback went to the log


def test_an_unauthenticated_upload_is_refused_before_its_body_is_sent(
    built_index: BuiltIndex, tmp_path: Path
) -> None:
    index = copy_index(built_index.path, tmp_path / "index")
    with running_server(index, env={"VIEWFINDER_API_KEYS": KEY}) as server:
        conn = _connection(server.url)
        conn.putrequest("POST", "/v1/images")
        conn.putheader("Content-Type", "multipart/form-data; boundary=b")
        conn.putheader("Content-Length", str(15 * 1024 * 1024))  # under the upload limit
        conn.endheaders()  # and not one byte of the body
        response = conn.getresponse()
        assert (
            response.status == 401
            and json.loads(response.read())["error"]["code"] == "unauthorized"
        )
        assert response.getheader("connection").lower() == "close"
        conn.close()


SCHEMATHESIS_CONFIG = """
# A JSON schema cannot say which bytes are a photo: a schema-valid upload may still be
# undecodable (422) or over the pixel limit (413).
[[operations]]
include-path-regex = "^/v1/(images|search)$"
include-method = "POST"
checks.positive_data_acceptance.expected-statuses = ["2xx", "401", "403", "404", "413", "422"]
"""


def test_schemathesis_finds_no_server_error_and_no_schema_violation(
    built_index: BuiltIndex, tmp_path: Path
) -> None:
    index = copy_index(built_index.path, tmp_path / "index")
    config = tmp_path / "schemathesis.toml"
    config.write_text(SCHEMATHESIS_CONFIG)
    st = Path(sys.executable).with_name("st")
    if not st.exists():
        pytest.skip("schemathesis is not installed: pip install -e '.[test]'")
    with running_server(index, env={"VIEWFINDER_API_KEYS": KEY}) as server:
        run = subprocess.run(
            [
                str(st),
                "--config-file",
                str(config),
                "run",
                f"{server.url}/openapi.json",
                "--checks",
                "all",
                "--seed",
                "1",
                "--max-examples",
                "10",
                "--workers",
                "1",
                "--no-color",
                "--generation-database",
                "none",
                "-H",
                f"Authorization: Bearer {KEY}",
            ],
            capture_output=True,
            text=True,
            timeout=600,
            cwd=tmp_path,
        )
    summary = run.stdout[run.stdout.find("SUMMARY") :]
    print(summary)
    assert run.returncode == 0, run.stdout[-6000:] + run.stderr[-2000:]
    assert "Tested: 10" in summary and " passed" in summary and "failure" not in summary
    assert "Internal Server Error" not in run.stdout and "500" not in summary
