"""The demo collection and the `viewfinder demo` command."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from viewfinder.service.api.settings import Settings
from viewfinder.service.cli import app, load_command
from viewfinder.service.cli import serve as serve_cli
from viewfinder.service.evaluation.demo_collection import (
    DEMO_PHOTOS,
    QUERIES_DIR,
    TRUTH_FILE,
    DemoCollectionOptions,
    load_photo,
    make_demo_collection,
)
from viewfinder.storage.index_store import IndexStore


def test_every_demo_photo_ships_with_scikit_image() -> None:
    for name in DEMO_PHOTOS:
        photo = load_photo(name)
        assert (
            photo.dtype == np.uint8
            and photo.ndim == 3
            and photo.shape[2] == 3
            and min(photo.shape[:2]) >= 128
        )


def test_queries_are_the_images_warped_by_the_recorded_homography(tmp_path: Path) -> None:
    options = DemoCollectionOptions(photos=("astronaut", "coins"))
    collection = make_demo_collection(tmp_path, options)
    assert sorted(p.name for p in collection.images_dir.iterdir()) == ["astronaut.jpg", "coins.jpg"]
    truth = json.loads((tmp_path / QUERIES_DIR / TRUTH_FILE).read_text())
    assert [t["image_id"] for t in truth] == ["astronaut.jpg", "coins.jpg"]
    for query, record in zip(collection.queries, truth, strict=True):
        image = cv2.imread(str(collection.images_dir / query.image_id))
        warped = cv2.imread(str(query.path))
        assert np.allclose(record["query_from_db"], query.query_from_db)
        h, w = image.shape[:2]
        corners = (
            np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], float) @ query.query_from_db.T
        )
        corners = corners[:, :2] / corners[:, 2:]
        assert corners.min() > -1 and (corners <= np.array(warped.shape[1::-1]) + 1).all()
        assert not np.allclose(query.query_from_db, np.eye(3), atol=1e-2)
        expected = cv2.warpPerspective(
            image, query.query_from_db, warped.shape[1::-1], borderValue=(255, 255, 255)
        )
        inside = cv2.warpPerspective(
            np.full((h, w), 255, np.uint8), query.query_from_db, warped.shape[1::-1]
        )
        inside = cv2.erode(inside, np.ones((5, 5), np.uint8)) > 0
        assert (
            np.abs(expected.astype(int) - warped.astype(int))[inside].mean() < 6
        )  # JPEG noise only
    again = make_demo_collection(tmp_path / "again", options)
    assert [q.path.read_bytes() for q in again.queries] == [
        q.path.read_bytes() for q in collection.queries
    ]


def test_demo_command_makes_a_collection_indexes_it_and_serves_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, isolated_environment: None
) -> None:
    served: list[Settings] = []
    monkeypatch.setattr(serve_cli, "run_server", served.append)
    monkeypatch.setattr(
        serve_cli,
        "make_demo_collection",
        lambda folder: make_demo_collection(
            folder, DemoCollectionOptions(photos=("camera", "coffee", "rocket"))
        ),
    )
    workdir = tmp_path / "demo"
    result = CliRunner().invoke(
        app,
        [
            "demo",
            "--workdir",
            str(workdir),
            "--port",
            "8600",
            "--branching",
            "4",
            "--depth",
            "2",
            "--workers",
            "1",
        ],
    )
    assert result.exit_code == 0, result.output
    assert (workdir / QUERIES_DIR / TRUTH_FILE).exists()
    assert served[0].index == str(workdir / "index.sqlite") and served[0].port == 8600
    store = IndexStore(served[0].index, create=False)
    assert store.live_image_ids() == {
        "camera.jpg",
        "coffee.jpg",
        "rocket.jpg",
    }  # queries are not indexed
    store.close()
    # A second run reuses the index; --images indexes a folder of one's own.
    again = CliRunner().invoke(
        app, ["demo", "--workdir", str(workdir), "--images", str(workdir / "images"), "--no-serve"]
    )
    assert again.exit_code == 0 and "already indexed 3" in again.output and len(served) == 1


def test_the_demo_folder_is_ignored_by_git() -> None:
    """After `viewfinder demo` in a checkout, `git status` does not list its folder."""
    workdir = next(p for p in load_command("demo").params if p.name == "workdir").default
    root = Path(__file__).resolve().parents[3]
    if shutil.which("git") is None or not (root / ".git").exists():
        pytest.skip("not a git checkout")
    for path in (f"{workdir}/", f"{workdir}/queries/astronaut.jpg", f"{workdir}/index.sqlite"):
        ignored = subprocess.run(
            ["git", "check-ignore", "--no-index", "-q", path], cwd=root, timeout=30
        )
        assert ignored.returncode == 0, f"{path} is not ignored by {root / '.gitignore'}"
