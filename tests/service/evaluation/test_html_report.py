"""`viewfinder eval --html` and `--plot`: a self-contained page of the worst queries, and one
precision-recall curve per benchmark and mode."""

from __future__ import annotations

import base64
import io
import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image
from synthetic_scenes import BUILD_OPTIONS
from test_scale_benchmark import NUM_SCENES, write_benchmark
from typer.testing import CliRunner

from viewfinder.service.cli import app
from viewfinder.service.evaluation.evaluate import EvaluationOptions, HitMatches, evaluate
from viewfinder.service.evaluation.html_report import (
    COLOURS,
    NUM_HITS,
    PAIR_HEIGHT,
    PAIR_LINES,
    ShownHit,
    WorstQuery,
    pair_picture,
    query_picture,
)
from viewfinder.service.evaluation.pr_plot import PrCurve, plot_curves
from viewfinder.service.search.query import SearchOptions
from viewfinder.service.search.verification import VerifyMode

OPTIONS = EvaluationOptions(
    search=SearchOptions(top_k=100, verify=VerifyMode.RANSAC), build=BUILD_OPTIONS
)


@pytest.fixture(scope="module")
def benchmarks(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """The 5 scenes twice, under two folders: each copy a wrong answer for the other's queries."""
    root = tmp_path_factory.mktemp("benchmarks")
    first = write_benchmark(root / "scenes")
    second = write_benchmark(root / "copies")
    second.write_text(json.dumps({**json.loads(second.read_text()), "name": "copies"}))
    return [first, second]


@pytest.fixture(scope="module")
def page(
    benchmarks: list[Path], tmp_path_factory: pytest.TempPathFactory
) -> tuple[str, dict, Path]:
    out = tmp_path_factory.mktemp("out")
    report = evaluate(
        benchmarks,
        out / "work",
        OPTIONS,
        progress=False,
        html_path=out / "report.html",
        plot_path=out / "pr.png",
    )
    return (out / "report.html").read_text(encoding="utf-8"), report, out


def test_the_page_is_self_contained(page: tuple[str, dict, Path]) -> None:
    text, _, _ = page
    assert text.startswith("<!DOCTYPE html>") and "<style>" in text
    assert not re.search(r"https?://|//[a-z0-9.-]+\.[a-z]{2,}/", text, re.IGNORECASE)
    assert "<link" not in text and "<script" not in text
    sources = re.findall(r'src="([^"]*)"', text)
    assert sources and all(
        s.startswith(("data:image/jpeg;base64,", "data:image/png;base64,")) for s in sources
    )


def test_the_page_shows_the_table_plot_and_at_most_five_worst_queries_each(
    page: tuple[str, dict, Path],
) -> None:
    text, report, _ = page
    assert text.count('class="figures"') == 2  # the benchmark table and the timings
    for entry in report["benchmarks"].values():
        assert f"<td>{entry['verified']['mAP']:.3f}</td>" in text
    assert text.count('alt="precision-recall curves" src="data:image/png;base64,') == 1
    sections = re.split(r"<h2>[^<]*: the \d+ worst queries</h2>", text)[1:]
    assert len(sections) == 2
    for section in sections:
        queries = section.count('<div class="query">')
        assert 1 <= queries <= 5 and queries == min(5, NUM_SCENES)
        hits = re.findall(
            r'<div class="hit (relevant|wrong|junk)"><img alt="" src="data:image/jpeg;base64,',
            section,
        )
        assert queries <= len(hits) <= queries * NUM_HITS  # the index's thumbnails, embedded
    # Each scene is indexed twice: the other folder's copy is a wrong hit, its own a right one.
    assert 'class="hit relevant"' in text and 'class="hit wrong"' in text
    aps = [float(a) for a in re.findall(r"<b>AP ([0-9.]+)</b>", sections[0])]
    assert aps == sorted(aps)


def test_the_plot_file_is_written_and_the_cli_prints_the_table(
    page: tuple[str, dict, Path], benchmarks: list[Path]
) -> None:
    _, _, out = page
    assert (out / "pr.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    result = CliRunner().invoke(
        app,
        [
            "eval",
            *map(str, benchmarks),
            "--workdir",
            str(out / "work"),
            "-q",
            "--verify",
            "ransac",
            "--format",
            "table",
        ],
    )
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert lines[1].split()[:4] == ["benchmark", "mode", "queries", "mAP"]
    assert "N-S" not in lines[1] and "H<5px" in lines[1]
    assert any(line.startswith("total") for line in lines)
    as_json = CliRunner().invoke(
        app,
        ["eval", *map(str, benchmarks), "--workdir", str(out / "work"), "-q", "--verify", "ransac"],
    )
    assert json.loads(as_json.output)["benchmarks"].keys() == {
        "scenes",
        "copies",
    }  # stdout stays JSON


def test_one_curve_per_benchmark_and_mode_with_its_map(tmp_path: Path) -> None:
    recall = np.linspace(0.0, 1.0, 11)
    curves = [
        PrCurve(name, mode, np.full(11, p), recall, p)
        for name, p in (("ukbench", 0.8), ("smvs", 0.6))
        for mode, p in (("bow", p), ("verified", p + 0.1))
    ]
    svg = plot_curves(curves, tmp_path / "pr.svg").read_text()
    # matplotlib writes each text it draws as a comment: one legend entry per curve.
    labels = re.findall(r"<!-- ([^>]*\(mAP [0-9.]+\)) -->", svg)
    assert sorted(labels) == sorted(c.label for c in curves) and len(labels) == 4
    assert "ukbench verified (mAP 0.900)" in labels


def test_the_outline_of_a_verified_hit_is_drawn_on_the_query(tmp_path: Path) -> None:
    path = tmp_path / "q.png"
    Image.fromarray(np.full((200, 400, 3), 255, np.uint8)).save(path)
    square = np.array([[100.0, 50.0], [300.0, 50.0], [300.0, 150.0], [100.0, 150.0]])
    query = WorstQuery(
        "q",
        path,
        0.5,
        None,
        (800, 400),  # searched at twice the file's size
        [ShownHit(1, "db/a", 30.0, "wrong", square), ShownHit(2, "db/b", 0.2, "relevant", None)],
        1,
    )
    with Image.open(io.BytesIO(query_picture(query, side=400))) as drawn:
        pixels = np.asarray(drawn.convert("RGB"), np.int16)
    red = np.array([int(COLOURS["wrong"][i : i + 2], 16) for i in (1, 3, 5)])
    assert (
        np.abs(pixels[25, 100] - red).max() < 60
    )  # the top edge, mapped to half size: (100, 50) → (50, 25)
    assert np.abs(pixels[100, 140] - 255).max() < 10  # inside the outline: untouched


def _pictures(section: str, alt: str) -> list[np.ndarray]:
    found = re.findall(rf'<img alt="{alt}" src="data:image/jpeg;base64,([^"]+)"', section)
    return [cv2.imdecode(np.frombuffer(base64.b64decode(b), np.uint8), 1) for b in found]


def test_each_worst_query_shows_its_best_verified_hit_with_the_matches(
    page: tuple[str, dict, Path],
) -> None:
    text, _, _ = page
    queries = text.split('<div class="query">')[1:]
    drawn = 0
    for query in queries:
        pictures = _pictures(query, "matches")
        if "no verified hit: no matches to draw" in query:
            assert not pictures
            continue
        (picture,) = pictures
        drawn += 1
        assert picture.shape[0] == PAIR_HEIGHT and picture.shape[1] > 1.5 * PAIR_HEIGHT
        caption = re.search(r"#\d+ (relevant|wrong|junk), [^:]+: (\d+) of its (\d+) inlier", query)
        assert caption is not None and int(caption.group(3)) >= 12
        assert int(caption.group(2)) == min(int(caption.group(3)), PAIR_LINES)
        # Lines of many colours join the two halves: not a grey photo and a thumbnail alone.
        hsv = cv2.cvtColor(picture, cv2.COLOR_BGR2HSV)
        assert np.count_nonzero(hsv[..., 1] > 150) > 500
    assert drawn >= len(queries) // 2
    # Still a page to mail: each of these pictures a small JPEG.
    assert max(len(b) for b in re.findall(r'alt="matches" src="([^"]+)"', text)) < 60_000


def test_the_pair_picture_draws_the_matches_and_the_outline(tmp_path: Path) -> None:
    path = tmp_path / "q.png"
    Image.fromarray(np.full((200, 400, 3), 255, np.uint8)).save(path)
    square = np.array([[100.0, 50.0], [300.0, 50.0], [300.0, 150.0], [100.0, 150.0]])
    matches = np.array([[150.0, 100.0, 40.0, 30.0], [250.0, 120.0, 60.0, 45.0]])
    hit = ShownHit(1, "db/a", 30.0, "relevant", square, HitMatches(matches, (80, 60)))
    query = WorstQuery("q", path, 0.5, None, (800, 400), [hit], 1)
    ok, thumbnail = cv2.imencode(".jpg", np.zeros((30, 40, 3), np.uint8))  # half size, black
    assert ok
    picture = cv2.imdecode(
        np.frombuffer(pair_picture(query, hit, thumbnail.tobytes(), height=200), np.uint8), 1
    )
    # The query at 200 px high (its frame is 800 × 400), the gap, the hit at 200 px high.
    assert picture.shape == (200, 400 + 8 + 267, 3)
    green = np.array([int(COLOURS["relevant"][i : i + 2], 16) for i in (5, 3, 1)])  # BGR
    assert np.abs(picture[25, 100].astype(int) - green).max() < 60  # (200, 50) at half size
    assert np.abs(picture[100, 120].astype(int) - 255).max() < 10  # inside: untouched
    db_end = picture[round((30.5) * 200 / 60 - 0.5), 408 + round(40.5 * 200 / 60 - 0.5)]
    assert db_end.max() > 120  # a match's dot on the black thumbnail
