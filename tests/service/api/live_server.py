"""A real `viewfinder serve` process (uvicorn) on 127.0.0.1 and a free port, for tests."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import httpx


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class ServerProcess:
    url: str
    process: subprocess.Popen
    log: IO[bytes]

    def output(self) -> str:
        """What the server printed so far."""
        self.log.flush()
        self.log.seek(0)
        return self.log.read().decode(errors="replace")

    def client(self, **kwargs: Any) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=30.0, **kwargs)


@contextmanager
def running_server(
    index: Path, workers: int = 1, env: dict[str, str] | None = None, timeout: float = 60.0
) -> Iterator[ServerProcess]:
    """`viewfinder serve` in a subprocess on 127.0.0.1 and a free port, ready when yielded."""
    port = free_port()
    environment = {k: v for k, v in os.environ.items() if not k.startswith("VIEWFINDER_")}
    environment.update(env or {})
    command = [
        sys.executable,
        "-c",
        "from viewfinder.service.cli import app; app()",
        "serve",
        "--index",
        str(index),
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--workers",
        str(workers),
        "--log-level",
        "warning",
    ]
    log = tempfile.TemporaryFile()  # a file, not a pipe: nothing blocks if the server logs a lot
    process = subprocess.Popen(command, env=environment, stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + timeout
        while True:
            if process.poll() is not None:
                log.seek(0)
                raise RuntimeError(
                    f"server exited with {process.returncode}:\n"
                    f"{log.read().decode(errors='replace')}"
                )
            try:
                if httpx.get(url + "/healthz", timeout=1.0).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("server did not start in time")
            time.sleep(0.1)
        yield ServerProcess(url, process, log)
    finally:
        process.terminate()
        try:
            process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
        log.close()
