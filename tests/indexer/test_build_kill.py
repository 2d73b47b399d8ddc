"""A `viewfinder build` killed with SIGKILL half-way, then re-run, indexes every image once,
on each backend."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from sqlalchemy import create_engine, select
from sqlalchemy.exc import DBAPIError
from synthetic_scenes import encode_png, textured_scene

from viewfinder.storage.database import database_url, sqlite_file
from viewfinder.storage.schema import images

NUM_IMAGES = 24


def _live_rows(engine) -> list[str]:  # noqa: ANN001 — an SQLAlchemy engine
    path = sqlite_file(engine.url)
    if path is not None and not path.exists():
        return []  # connecting would create the file
    try:
        with engine.connect() as conn:
            return list(
                conn.execute(select(images.c.image_id).where(images.c.deleted.is_(False))).scalars()
            )
    except DBAPIError:  # tables not created yet (or the file not there yet)
        return []


def _build_command(folder: Path, index: str) -> list[str]:
    # The installed `viewfinder` console script, run with this interpreter.
    return [
        sys.executable,
        "-c",
        "from viewfinder.service.cli import app; app()",
        "build",
        str(folder),
        "--index",
        index,
        "--branching",
        "4",
        "--depth",
        "3",
        "--workers",
        "1",
        "--batch-size",
        "2",
        "--quiet",
    ]


@pytest.mark.skipif(os.name != "posix", reason="needs SIGKILL")
def test_build_killed_half_way_resumes_and_indexes_each_image_once(
    tmp_path: Path, index_location: str
) -> None:
    folder = tmp_path / "images"
    (folder / "sub").mkdir(parents=True)
    for i in range(NUM_IMAGES):
        target = folder / ("sub" if i % 3 == 0 else "") / f"img{i:02d}.png"
        target.write_bytes(encode_png(textured_scene(i)))
    engine = create_engine(database_url(index_location))
    try:
        process = subprocess.Popen(
            _build_command(folder, index_location),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and len(_live_rows(engine)) < NUM_IMAGES // 3:
            if process.poll() is not None:
                break
            time.sleep(0.05)
        assert process.poll() is None, "the build finished before it could be interrupted"
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=30)
        partial = _live_rows(engine)
        assert 0 < len(partial) < NUM_IMAGES

        rerun = subprocess.run(
            _build_command(folder, index_location), capture_output=True, text=True, timeout=300
        )
        assert rerun.returncode == 0, rerun.stderr
        assert f"already indexed {len(partial)}" in rerun.stdout
        rows = _live_rows(engine)
        expected = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*.png"))
        assert sorted(rows) == expected  # every image, each exactly once
    finally:
        engine.dispose()
