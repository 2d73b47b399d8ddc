"""A `viewfinder build` killed with SIGKILL half-way, then re-run, indexes every image once."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from synthetic_scenes import encode_png, textured_scene

NUM_IMAGES = 24


def _live_rows(index: Path) -> list[str]:
    if not index.exists():
        return []
    try:
        with sqlite3.connect(index, timeout=30) as conn:
            return [r[0] for r in conn.execute("SELECT image_id FROM images WHERE deleted = 0")]
    except sqlite3.OperationalError:  # tables not created yet
        return []


def _build_command(folder: Path, index: Path) -> list[str]:
    # The installed `viewfinder` console script, run with this interpreter.
    return [sys.executable, "-c", "from viewfinder.service.cli import app; app()", "build", str(folder),
            "--index", str(index), "--branching", "4", "--depth", "3", "--workers", "1", "--batch-size", "2",
            "--quiet"]


@pytest.mark.skipif(os.name != "posix", reason="needs SIGKILL")
def test_build_killed_half_way_resumes_and_indexes_each_image_once(tmp_path: Path) -> None:
    folder = tmp_path / "images"
    (folder / "sub").mkdir(parents=True)
    for i in range(NUM_IMAGES):
        target = folder / ("sub" if i % 3 == 0 else "") / f"img{i:02d}.png"
        target.write_bytes(encode_png(textured_scene(i)))
    index = tmp_path / "index.sqlite"
    process = subprocess.Popen(_build_command(folder, index),
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(_live_rows(index)) < NUM_IMAGES // 3:
        if process.poll() is not None:
            break
        time.sleep(0.05)
    assert process.poll() is None, "the build finished before it could be interrupted"
    process.send_signal(signal.SIGKILL)
    process.wait(timeout=30)
    partial = _live_rows(index)
    assert 0 < len(partial) < NUM_IMAGES

    rerun = subprocess.run(_build_command(folder, index), capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    assert f"already indexed {len(partial)}" in rerun.stdout
    rows = _live_rows(index)
    expected = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*.png"))
    assert sorted(rows) == expected  # every image, each exactly once
