"""`viewfinder eval`: the same figures on an index given by `--index` (SQLite file or
PostgreSQL URL) as in the work folder's own index."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
from synthetic_scenes import BUILD_OPTIONS
from test_scale_benchmark import write_benchmark
from typer.testing import CliRunner

from viewfinder.service.cli import app
from viewfinder.service.evaluation.evaluate import EvaluationOptions, evaluate
from viewfinder.service.search.query import SearchOptions
from viewfinder.service.search.verification import VerifyMode

OPTIONS = EvaluationOptions(
    search=SearchOptions(top_k=100, verify=VerifyMode.RANSAC), build=BUILD_OPTIONS
)


@pytest.fixture(scope="module")
def bench(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_benchmark(tmp_path_factory.mktemp("bench") / "scenes")


@pytest.fixture(scope="module")
def workdir_report(bench: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    return evaluate([bench], tmp_path_factory.mktemp("eval"), OPTIONS, progress=False)


def test_an_index_given_by_location_gives_the_work_folders_figures(
    bench: Path, workdir_report: dict, index_location: str, backend: str, tmp_path: Path
) -> None:
    report = evaluate(
        [bench], tmp_path / "work", OPTIONS, progress=False, index_location=index_location
    )
    assert report["benchmarks"] == workdir_report["benchmarks"]
    assert report["index"]["backend"] == backend
    assert report["index"]["images"] == workdir_report["index"]["images"] == 5
    assert report["index"]["build_seconds"] > 0 and report["index"]["query_seconds"] > 0
    assert not (
        tmp_path / "work" / "index.sqlite"
    ).exists()  # only the query features are kept there
    # A second run reuses that index: nothing is built again, the figures are the same.
    again = evaluate(
        [bench], tmp_path / "work", OPTIONS, progress=False, index_location=index_location
    )
    assert again["index"]["built_now"] == 0 and again["benchmarks"] == report["benchmarks"]


def test_an_index_holding_other_images_is_refused(bench: Path, tmp_path: Path) -> None:
    other = write_benchmark(tmp_path / "other")  # the same scenes under another folder: other ids
    data = json.loads(other.read_text())
    other.write_text(json.dumps({**data, "name": "other"}))
    index = tmp_path / "shared.sqlite"
    evaluate([other], tmp_path / "a", OPTIONS, progress=False, index_location=index)
    result = CliRunner().invoke(
        app, ["eval", str(bench), "--workdir", str(tmp_path / "b"), "--index", str(index), "-q"]
    )
    assert result.exit_code != 0
    assert "holds other images" in result.output and "Traceback" not in result.output


def _ranking_lengths(path: Path) -> dict[str, int]:
    lengths: dict[str, int] = {}
    for line in path.read_text().splitlines():
        query = line.split("\t")[0]
        lengths[query] = lengths.get(query, 0) + 1
    return lengths


def test_eval_ranks_the_whole_collection_unless_given_a_length(bench: Path, tmp_path: Path) -> None:
    full = evaluate(
        [bench], tmp_path / "work", OPTIONS, rankings_path=tmp_path / "full.tsv", progress=False
    )
    cut = evaluate(
        [bench],
        tmp_path / "work",
        replace(OPTIONS, ranking_length=1),
        rankings_path=tmp_path / "cut.tsv",
        progress=False,
    )
    assert full["settings"]["ranking_length"] == "all" and cut["settings"]["ranking_length"] == 1
    full_lengths, cut_lengths = (
        _ranking_lengths(tmp_path / "full.tsv"),
        _ranking_lengths(tmp_path / "cut.tsv"),
    )
    assert set(cut_lengths.values()) == {1} and full_lengths.keys() == cut_lengths.keys()
    assert max(full_lengths.values()) > 1 and max(full_lengths.values()) <= full["index"]["images"]
    for mode in ("bow", "verified"):
        figures, short = full["benchmarks"]["scenes"][mode], cut["benchmarks"]["scenes"][mode]
        # Up to 100 images the whole ranking and its first 100 are the same here (5 images).
        assert figures["mAP_at_100"] == figures["mAP"]
        assert (
            short["mAP"] <= figures["mAP"] and short["precision_at_1"] == figures["precision_at_1"]
        )


def test_eval_refuses_a_ranking_length_below_one(bench: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="ranking_length"):
        replace(OPTIONS, ranking_length=0)
    result = CliRunner().invoke(
        app, ["eval", str(bench), "--workdir", str(tmp_path), "--ranking-length", "0"]
    )
    assert result.exit_code == 2 and "Traceback" not in result.output


def test_eval_with_expand_reports_it_and_times_it(
    bench: Path, workdir_report: dict, tmp_path: Path
) -> None:
    result = CliRunner().invoke(
        app,
        [
            "eval",
            str(bench),
            "--workdir",
            str(tmp_path),
            "--expand",
            "-q",
            "--report",
            str(tmp_path / "report.json"),
        ],
    )
    assert result.exit_code == 0, result.output
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["settings"]["expand"] is True and workdir_report["settings"]["expand"] is False
    assert report["timing_ms"]["expand"]["p50"] > 0 and "expand" not in workdir_report["timing_ms"]
    # Every image verified without expansion is verified with it.
    assert (
        report["benchmarks"]["scenes"]["verified"]["mAP"]
        >= workdir_report["benchmarks"]["scenes"]["verified"]["mAP"]
    )
