#!/usr/bin/env python3
"""A shard worker killed under load: `benchmarks/load.py` against a sharded service whose
shards are Dask actors, one of whose workers is killed with SIGKILL and started again.

    python benchmarks/shard_faults.py LAYOUT [--workers 2] [--kill-at 20] [--restart-at 40]
        [--seconds 60] [--clients 16] [--write-ratio 0.2] [--port 8890] [--images DIR]

It starts a Dask scheduler and `--workers` one-thread workers (each `dask worker
--no-nanny`, so that nothing restarts a killed one), then `viewfinder serve --index LAYOUT
--cluster tcp://…` on `--port`, and runs `load.py` against it for `--seconds`. At
`--kill-at` seconds the last worker started gets SIGKILL (with as many workers as shards,
Dask places one shard's actor on each); at `--restart-at` a new worker joins. The last line
on stdout is one JSON object: load.py's figures (searches answered `partial`, writes refused,
server errors, lost acknowledged adds, deleted images returned, stale reads) and when each
event happened.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx

BIN = Path(sys.executable).parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _worker(scheduler: str, name: str) -> subprocess.Popen:
    return subprocess.Popen(
        [str(BIN / "dask"), "worker", scheduler, "--nthreads", "1", "--no-nanny"]
        + ["--name", name, "--no-dashboard"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


def _wait_ready(url: str, seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.5)
    raise TimeoutError(f"{url} never became ready")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("layout", type=Path)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--kill-at", type=float, default=20.0)
    parser.add_argument("--restart-at", type=float, default=40.0)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--clients", type=int, default=16)
    parser.add_argument("--write-ratio", type=float, default=0.2)
    parser.add_argument("--port", type=int, default=8890)
    parser.add_argument("--images", type=Path, default=None)
    args = parser.parse_args(argv)
    port = _free_port()
    scheduler_address = f"tcp://127.0.0.1:{port}"
    processes: list[subprocess.Popen] = []
    events: dict[str, float] = {}
    try:
        processes.append(
            subprocess.Popen(
                [str(BIN / "dask"), "scheduler", "--port", str(port), "--no-dashboard"],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
        )
        time.sleep(2)
        workers = [_worker(scheduler_address, f"shard-worker-{i}") for i in range(args.workers)]
        processes += workers
        env = {**os.environ, "VIEWFINDER_SHARD_DEADLINE_SECONDS": "10"}
        server = subprocess.Popen(
            [str(BIN / "viewfinder"), "serve", "--index", str(args.layout)]
            + ["--cluster", scheduler_address, "--port", str(args.port)],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        processes.append(server)
        url = f"http://127.0.0.1:{args.port}"
        _wait_ready(url, 120)
        load = [sys.executable, str(Path(__file__).with_name("load.py")), "--url", url]
        load += ["--clients", str(args.clients), "--seconds", str(args.seconds)]
        load += ["--write-ratio", str(args.write_ratio)]
        if args.images is not None:
            load += ["--images", str(args.images)]
        started = time.monotonic()
        run = subprocess.Popen(load, stdout=subprocess.PIPE, text=True)

        def faults() -> None:
            time.sleep(args.kill_at)
            victim = workers[-1]
            victim.send_signal(signal.SIGKILL)
            events["killed_at_s"] = round(time.monotonic() - started, 1)
            time.sleep(max(args.restart_at - args.kill_at, 0))
            processes.append(_worker(scheduler_address, "shard-worker-restarted"))
            events["restarted_at_s"] = round(time.monotonic() - started, 1)

        thread = threading.Thread(target=faults, daemon=True)
        thread.start()
        out, _ = run.communicate()
        thread.join(timeout=5)
        ready = httpx.get(f"{url}/readyz", timeout=10).json()
    finally:
        for process in reversed(processes):
            if process.poll() is None:
                process.terminate()
        for process in processes:
            try:
                process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                process.kill()
    lines = [line for line in (out or "").splitlines() if line.startswith("{")]
    figures = json.loads(lines[-1]) if lines else {"error": "load.py printed no figures"}
    print(json.dumps({**figures, **events, "readyz_at_end": ready, "workers": args.workers}))
    return run.returncode


if __name__ == "__main__":
    raise SystemExit(main())
