"""`viewfinder query PHOTO --draw OUT.png`: the photo and its top hit side by side, the hit
from its source file or, once that is gone, from its stored thumbnail; no lines when
nothing is verified; and the misuses refused."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from demo_index import BuiltIndex, copy_index
from synthetic_scenes import encode_png, textured_scene
from typer.testing import CliRunner, Result

from viewfinder.service.cli import app
from viewfinder.service.search.match_drawing import MatchDrawingOptions
from viewfinder.service.search.visual_index import VisualIndex

GAP = MatchDrawingOptions().gap
AMBER = np.array(MatchDrawingOptions().outline_colour)


def _run(*args: object) -> Result:
    return CliRunner().invoke(app, [str(a) for a in args], terminal_width=200)


@pytest.fixture
def index_with_source(built_index: BuiltIndex, tmp_path: Path) -> tuple[Path, Path]:
    """A copy of the demo index whose coins.jpg was added again from a file of this test's
    own (its source path), and that file."""
    index = copy_index(built_index.path, tmp_path / "index")
    source = tmp_path / "photos" / "coins.jpg"
    source.parent.mkdir()
    shutil.copyfile(built_index.collection.images_dir / "coins.jpg", source)
    added = _run("add", source, "--index", index)
    assert added.exit_code == 0 and "replaced coins.jpg" in added.output, added.output
    return index, source


def _expected_size(query: Path, db_size: tuple[int, int]) -> tuple[int, int]:
    """(width, height) of the drawing: both images at the query's height, side by side."""
    height, width = cv2.imread(str(query)).shape[:2]
    return width + GAP + round(db_size[0] * height / db_size[1]), height


def _on_outline(picture: np.ndarray, polygon: list[list[float]]) -> float:
    """The fraction of points along `polygon`'s edges (picture pixels) in the outline's
    colour."""
    corners = np.array(polygon)
    along = np.linspace(0.05, 0.95, 40)[:, None, None]
    points = corners + along * (np.roll(corners, -1, axis=0) - corners)  # (40, 4, 2)
    x, y = np.round(points.reshape(-1, 2)).astype(int).T
    inside = (x >= 0) & (x < picture.shape[1]) & (y >= 0) & (y < picture.shape[0])
    colours = picture[y[inside], x[inside]].astype(int)
    return float(np.mean(np.all(np.abs(colours - AMBER) < 40, axis=1)))


def test_draw_from_the_source_file_then_from_the_thumbnail(
    index_with_source: tuple[Path, Path], built_index: BuiltIndex, tmp_path: Path
) -> None:
    index, source = index_with_source
    query = next(q for q in built_index.collection.queries if q.image_id == "coins.jpg").path
    with VisualIndex.open(index) as opened:
        record = opened.get("coins.jpg")
    assert record is not None and record.source_path == str(source)
    db_size = (record.width, record.height)
    width, height = _expected_size(query, db_size)
    query_width = cv2.imread(str(query)).shape[1]

    out = tmp_path / "drawn.png"
    result = _run("query", query, "--index", index, "--top-k", 3, "--draw", out, "--json")
    assert result.exit_code == 0, result.output
    top = json.loads(result.stdout)["results"][0]  # stdout keeps only the hits
    assert top["image_id"] == "coins.jpg" and len(top["matches"]) == top["num_inliers"]
    assert f"drawn from source file {source}" in result.stderr
    assert "inliers and its outline" in result.stderr
    drawn = cv2.imread(str(out))
    assert drawn.shape == (height, width, 3)
    # The right side is the source image at the query's height, where no line covers it.
    right = cv2.resize(cv2.imread(str(source)), (width - query_width - GAP, height))
    difference = np.abs(drawn[:, query_width + GAP :].astype(int) - right).max(axis=2)
    assert np.mean(difference <= 2) > 0.4
    # Lines cross the gap between the images; the outline is drawn on the query.
    gap = drawn[:, query_width : query_width + GAP]
    assert np.count_nonzero(np.any(gap < 200, axis=2)) > 50
    assert _on_outline(drawn, top["polygon"]) > 0.8

    source.rename(tmp_path / "moved.jpg")
    again = tmp_path / "again.png"
    result = _run("query", query, "--index", index, "--top-k", 3, "--draw", again)
    assert result.exit_code == 0, result.output
    assert "drawn from the stored thumbnail (160 px" in result.stderr
    assert f"source file {source} unreadable" in result.stderr
    from_thumbnail = cv2.imread(str(again))
    assert from_thumbnail.shape == drawn.shape  # scaled up to the size indexed
    # The same picture, blurrier: the thumbnail stretched over the image's stored size.
    blur = np.abs(from_thumbnail.astype(int) - drawn).max(axis=2)
    assert np.median(blur[:, :query_width]) == 0 and np.median(blur[:, query_width:]) < 40


def test_without_a_verified_hit_the_first_is_drawn_without_lines(
    built_index: BuiltIndex, tmp_path: Path
) -> None:
    photo = tmp_path / "unknown.png"
    photo.write_bytes(encode_png(textured_scene(7)))
    out = tmp_path / "unverified.jpg"
    result = _run("query", photo, "--index", built_index.path, "--draw", out)
    assert result.exit_code == 0, result.output
    assert "(first hit): no verified hit, so no matches or outline" in result.stderr
    first = result.stdout.splitlines()[1].split()
    assert first[3] == "0"  # no inliers
    with VisualIndex.open(built_index.path) as index:
        record = index.get(first[4])
    assert record is not None
    assert f"drawn from source file {record.source_path}" in result.stderr
    drawn = cv2.imread(str(out))
    width, height = _expected_size(photo, (record.width, record.height))
    assert drawn.shape == (height, width, 3)
    gap = drawn[:, width - GAP - round(record.width * height / record.height) :][:, :GAP]
    assert np.all(gap[:, 1:-1] > 235)  # blank (JPEG): no line crosses it


def test_draw_takes_one_photo_and_a_picture_name(built_index: BuiltIndex, tmp_path: Path) -> None:
    queries = [q.path for q in built_index.collection.queries[:2]]
    several = _run("query", *queries, "--index", built_index.path, "--draw", tmp_path / "x.png")
    assert several.exit_code == 2 and "--draw draws one photo's top hit" in several.output
    bad = _run("query", queries[0], "--index", built_index.path, "--draw", tmp_path / "x.gif")
    assert bad.exit_code == 2 and ".png" in bad.output
    assert not list(tmp_path.iterdir())
