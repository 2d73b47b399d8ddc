#!/usr/bin/env python
"""A real server on a full disk and on a read-only index: what each answers.

    sudo python benchmarks/storage_faults.py [--workdir /tmp/viewfinder-faults] [--size-mb 20]

Needs root (it mounts file systems). Builds the demo index once (`viewfinder demo --no-serve`),
then runs `viewfinder serve` on a copy of it in three places and sends real requests:

- **full disk**: the index on a `--size-mb` tmpfs (`mount -t tmpfs -o size=…`), the rest of
  the file system filled by a filler file until the kernel says ENOSPC. An add must get
  507 `insufficient_storage` with a message, searches and reads must still work, and adds
  must work again once the filler is removed.
- **read-only mount**: the index file `chmod 444` in a folder bind-mounted read-only (the
  server cannot create the WAL's side files there). Searches and reads must work, an add
  must get 503 `read_only`; `viewfinder query` on it must work too.
- **immutable file**: the index file `chattr +i` in a writable folder: the same answers.

Every response is printed with its status and time; the last line on stdout is one JSON
object with the figures. Exit status 1 when an answer is not the expected one.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx

TESTS = Path(__file__).resolve().parents[1] / "tests"
sys.path[:0] = [str(TESTS / "service" / "api"), str(TESTS)]
from live_server import running_server  # noqa: E402  (the tests' real `viewfinder serve` process)
from mounts import fill, immutable, read_only_view, tmpfs  # noqa: E402  (the tests' mounts, root only)

#: `viewfinder` as this interpreter runs it.
VIEWFINDER = [sys.executable, "-c", "from viewfinder.service.cli import app; app()"]


def _run(*command: str) -> None:
    subprocess.run(command, check=True)


class Probe:
    """Requests to one server, each recorded as (what, status, code, ms)."""

    def __init__(self, url: str, image: bytes, query: bytes) -> None:
        self.client = httpx.Client(base_url=url, timeout=120)
        self.image, self.query = image, query
        self.answers: list[dict[str, Any]] = []

    def _record(self, what: str, response: httpx.Response, started: float) -> httpx.Response:
        body = (
            response.json()
            if response.headers.get("content-type", "").startswith("application/json")
            else {}
        )
        error = body.get("error", {}) if isinstance(body, dict) else {}
        answer = {
            "what": what,
            "status": response.status_code,
            "code": error.get("code"),
            "message": error.get("message"),
            "ms": round((time.perf_counter() - started) * 1e3, 1),
        }
        if what == "search" and response.status_code == 200:
            answer["top_hit"] = body["results"][0]["image_id"] if body["results"] else None
        self.answers.append(answer)
        print(json.dumps(answer), file=sys.stderr)
        return response

    def add(self, image_id: str) -> httpx.Response:
        started = time.perf_counter()
        return self._record(
            f"add {image_id}",
            self.client.post(
                "/v1/images", files={"file": ("photo.jpg", self.image)}, data={"image_id": image_id}
            ),
            started,
        )

    def search(self) -> httpx.Response:
        started = time.perf_counter()
        return self._record(
            "search", self.client.post("/v1/search", files={"file": ("q.jpg", self.query)}), started
        )

    def list(self) -> httpx.Response:
        started = time.perf_counter()
        return self._record("list", self.client.get("/v1/images", params={"limit": 5}), started)


def full_disk(
    index: Path, workdir: Path, size_mb: int, image: bytes, query: bytes
) -> dict[str, Any]:
    with tmpfs(workdir / "tmpfs", size_mb) as disk:
        copy = Path(shutil.copy(index, disk / "index.sqlite"))
        with running_server(copy, timeout=300) as server:
            probe = Probe(server.url, image, query)
            ok_before = probe.add("before-full").status_code
            filler = fill(disk)
            filler_bytes, free = filler.stat().st_size, shutil.disk_usage(disk).free
            full = [probe.add(f"while-full-{i}") for i in range(3)]
            searches = [probe.search() for _ in range(2)]
            listed = probe.list()
            filler.unlink()
            after = probe.add("after-freed")
            checks = {
                "add_before_full_201": ok_before == 201,
                "adds_while_full_507": all(r.status_code == 507 for r in full),
                "507_has_message": all(
                    r.json()["error"]["code"] == "insufficient_storage" for r in full
                ),
                "searches_while_full_200": all(r.status_code == 200 for r in searches),
                "list_while_full_200": listed.status_code == 200,
                "add_after_freeing_201": after.status_code == 201,
                "no_traceback": all(
                    "Traceback" not in r.text for r in [*full, *searches, listed, after]
                ),
            }
            return {
                "filler_bytes": filler_bytes,
                "free_bytes_when_full": free,
                "answers": probe.answers,
                "checks": checks,
            }


def read_only(
    index: Path, workdir: Path, image: bytes, query: bytes, query_path: Path
) -> dict[str, Any]:
    source = workdir / "ro-source"
    shutil.rmtree(source, ignore_errors=True)
    source.mkdir(parents=True)
    copy = Path(shutil.copy(index, source / "index.sqlite"))
    copy.chmod(0o444)
    results: dict[str, Any] = {}
    with read_only_view(source, workdir / "ro-mount") as mount:
        served = mount / "index.sqlite"
        results["read_only_mount"] = _serve_read_only(served, image, query)
        started = time.perf_counter()
        cli = subprocess.run(
            [*VIEWFINDER, "query", str(query_path), "--index", str(served), "--top-k", "3"],
            capture_output=True,
            text=True,
        )
        results["read_only_mount"]["cli_query"] = {
            "exit": cli.returncode,
            "ms": round((time.perf_counter() - started) * 1e3),
            "output": cli.stdout,
        }
        results["read_only_mount"]["checks"]["cli_query_works"] = cli.returncode == 0
    copy.chmod(0o644)
    with immutable(copy):
        results["immutable_file"] = _serve_read_only(copy, image, query)
    return results


def _serve_read_only(index: Path, image: bytes, query: bytes) -> dict[str, Any]:
    with running_server(index, timeout=300) as server:
        probe = Probe(server.url, image, query)
        searches = [probe.search() for _ in range(2)]
        listed = probe.list()
        adds = [probe.add("on-read-only")]
        deleted = server.client().delete("/v1/images/astronaut.jpg")
        probe.answers.append(
            {
                "what": "delete astronaut.jpg",
                "status": deleted.status_code,
                "code": deleted.json()["error"]["code"] if deleted.status_code >= 400 else None,
            }
        )
        return {
            "answers": probe.answers,
            "checks": {
                "searches_200": all(r.status_code == 200 for r in searches),
                "list_200": listed.status_code == 200,
                "add_503_read_only": all(
                    r.status_code == 503 and r.json()["error"]["code"] == "read_only" for r in adds
                ),
                "delete_503_read_only": deleted.status_code == 503,
            },
        }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/viewfinder-faults"))
    parser.add_argument(
        "--size-mb", type=int, default=20, help="Size of the tmpfs holding the index, MiB."
    )
    args = parser.parse_args()
    demo = args.workdir / "demo"
    if not (demo / "index.sqlite").exists():
        _run(*VIEWFINDER, "demo", "--no-serve", "--workdir", str(demo))
    images = sorted((demo / "images").iterdir())
    queries = sorted((demo / "queries").iterdir())
    image, query = images[0].read_bytes(), queries[0]
    report = {
        "full_disk": full_disk(
            demo / "index.sqlite", args.workdir, args.size_mb, image, query.read_bytes()
        ),
        **read_only(demo / "index.sqlite", args.workdir, image, query.read_bytes(), query),
    }
    failed = [
        f"{part}.{name}"
        for part, result in report.items()
        for name, ok in result["checks"].items()
        if not ok
    ]
    report["failed_checks"] = failed
    print(json.dumps(report))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
