"""`viewfinder bench build`: the three timed runs and the figures they give."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from synthetic_scenes import BUILD_OPTIONS, write_scenes
from typer.testing import CliRunner

from viewfinder.service.cli import app
from viewfinder.service.evaluation.build_benchmark import BuildBenchmarkOptions, run_build_benchmark


def test_the_benchmark_times_extraction_and_both_builds(tmp_path: Path) -> None:
    folder = tmp_path / "images"
    write_scenes(folder, range(6))
    workdir = tmp_path / "new" / "work"  # made when missing
    result = run_build_benchmark(
        folder, BuildBenchmarkOptions(build=BUILD_OPTIONS), workdir, progress=False
    )
    assert result["images"] == 6 and result["failed"] == 0
    for key in ("sift_images_per_s", "build_images_per_s", "build_with_training_images_per_s"):
        assert result[key] > 0
    assert result["ratio"] == pytest.approx(
        result["build_images_per_s"] / result["sift_images_per_s"], rel=0.01
    )
    assert result["build_with_training_seconds"] > 0 and result["peak_rss_mb"] > 0
    assert workdir.is_dir() and list(workdir.rglob("*.sqlite")) == []  # its indexes were temporary


def test_an_empty_folder_is_an_error_not_a_crash(tmp_path: Path) -> None:
    result = CliRunner().invoke(app, ["bench", "build", str(tmp_path), "--workers", "1", "-q"])
    assert result.exit_code == 2 and "no images under" in result.output


def test_the_command_prints_one_json_line(tmp_path: Path) -> None:
    folder = tmp_path / "images"
    write_scenes(folder, range(3))
    result = CliRunner().invoke(app, ["bench", "build", str(folder), "--workers", "1", "-q"])
    assert result.exit_code == 0, result.output
    figures = json.loads(result.output.strip().splitlines()[-1])
    assert figures["images"] == 3 and figures["ratio"] > 0
