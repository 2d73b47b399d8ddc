"""Loading and validating benchmark.json files."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from viewfinder.service.evaluation.benchmark import (
    Benchmark,
    BenchmarkFormatError,
    BenchmarkQuery,
    load_benchmark,
)


def _valid() -> dict[str, Any]:
    return {
        "name": "toy-bench",
        "description": "two scenes",
        "database": ["scene/a1.png", "scene/a2.png", "scene/b1.png"],
        "queries": [
            {
                "image": "scene/a1.png",
                "relevant": ["scene/a2.png"],
                "junk": ["scene/b1.png"],
                "roi": None,
            },
            {"image": "scene/b1.png", "relevant": ["scene/a1.png"], "roi": [1, 2, 30.5, 40]},
        ],
        "queries_in_database": True,
        "homographies": [
            {"src": "scene/a1.png", "dst": "scene/a2.png", "H": [[1, 0, 3], [0, 1, 0], [0, 0, 1]]},
        ],
    }


def _write(tmp_path: Path, content: Any, folder: str = "toy") -> Path:
    root = tmp_path / folder
    root.mkdir(parents=True, exist_ok=True)
    file = root / "benchmark.json"
    file.write_text(content if isinstance(content, str) else json.dumps(content), encoding="utf-8")
    return file


def test_load_from_file_and_folder(tmp_path: Path) -> None:
    file = _write(tmp_path, _valid())
    benchmark = load_benchmark(file)
    assert benchmark == load_benchmark(file.parent)
    assert benchmark.name == "toy-bench"
    assert benchmark.folder_name == "toy"
    assert benchmark.root == file.parent.resolve()
    assert benchmark.database == ("scene/a1.png", "scene/a2.png", "scene/b1.png")
    assert benchmark.queries_in_database is True
    assert benchmark.queries[0] == BenchmarkQuery(
        "scene/a1.png", ("scene/a2.png",), ("scene/b1.png",), None
    )
    assert benchmark.queries[1].junk == ()
    assert benchmark.queries[1].roi == (1.0, 2.0, 30.5, 40.0)
    (pair,) = benchmark.homographies
    assert (pair.src, pair.dst) == ("scene/a1.png", "scene/a2.png")
    assert pair.H.shape == (3, 3) and pair.H.dtype == np.float64
    np.testing.assert_array_equal(pair.H, [[1, 0, 3], [0, 1, 0], [0, 0, 1]])
    assert not pair.H.flags.writeable


def test_names_stay_relative_and_qualify_with_folder(tmp_path: Path) -> None:
    benchmark = load_benchmark(_write(tmp_path, _valid()))
    assert benchmark.qualify("scene/a1.png") == "toy/scene/a1.png"
    assert benchmark.image_path("scene/a1.png") == benchmark.root / "scene" / "a1.png"
    assert benchmark.query_names() == ("toy/scene/a1.png", "toy/scene/b1.png#roi1")


def test_homographies_optional(tmp_path: Path) -> None:
    raw = _valid()
    del raw["homographies"]
    del raw["description"]
    assert load_benchmark(_write(tmp_path, raw)).homographies == ()


def test_benchmark_is_frozen(tmp_path: Path) -> None:
    benchmark: Benchmark = load_benchmark(_write(tmp_path, _valid()))
    with pytest.raises(AttributeError):
        benchmark.name = "other"  # type: ignore[misc]


def _broken(edit: Any) -> dict[str, Any]:
    raw = _valid()
    edit(raw)
    return raw


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        (_broken(lambda r: r.pop("database")), "missing key 'database'"),
        (_broken(lambda r: r.pop("queries_in_database")), "missing key 'queries_in_database'"),
        (_broken(lambda r: r["queries"][0].pop("relevant")), "queries[0]: missing key 'relevant'"),
        (
            _broken(lambda r: r["queries"][1]["relevant"].append("elsewhere.png")),
            "'elsewhere.png' is not in 'database'",
        ),
        (
            _broken(lambda r: r["queries"][0]["junk"].append("nowhere.png")),
            "'nowhere.png' is not in 'database'",
        ),
        (
            _broken(lambda r: r["queries"][0].update(junk=["scene/a2.png"])),
            "both relevant and junk",
        ),
        (
            _broken(lambda r: r["queries"][0].update(relevant=[])),
            "queries[0].relevant: List should have at least 1",
        ),
        (_broken(lambda r: r["queries"][1].update(roi=[0, 0, 10])), "queries[1].roi"),
        (_broken(lambda r: r["queries"][1].update(roi=[10, 0, 5, 5])), "queries[1].roi"),
        (_broken(lambda r: r["queries"][1].update(roi="whole")), "queries[1].roi"),
        (
            _broken(lambda r: r["homographies"][0].update(H=[[1, 0], [0, 1]])),
            "homographies[0].H[0]: List should have",
        ),
        (
            _broken(lambda r: r["homographies"][0].update(H=[[1, 0, 0], [0, 1, 0]])),
            "homographies[0].H",
        ),
        (
            _broken(lambda r: r["homographies"][0].update(H=[[1, 0, 0], [0, 1], [0, 0, 1]])),
            "homographies[0].H",
        ),
        (_broken(lambda r: r["homographies"][0].update(H=[[0, 0, 0]] * 3)), "singular"),
        (_broken(lambda r: r["homographies"][0].update(dst="gone.png")), "'gone.png' is neither"),
        (_broken(lambda r: r["homographies"][0].pop("H")), "homographies[0]: missing key 'H'"),
        (_broken(lambda r: r["database"].append("scene/a1.png")), "more than once"),
        (_broken(lambda r: r["database"].append("../outside.png")), "relative path"),
        (
            _broken(lambda r: r.update(queries_in_database="yes")),
            "queries_in_database: Input should be a valid bool",
        ),
        (
            _broken(
                lambda r: r["queries"].append({"image": "q.png", "relevant": ["scene/a1.png"]})
            ),
            "queries[2].image",
        ),
        (
            _broken(lambda r: r["queries"][1].update(roi=[True, 0, 5, 5])),
            "queries[1].roi[0]: Input should be a valid",
        ),
        (
            _broken(lambda r: r["queries"][1].update(roi=[-1, 0, 5, 5])),
            "queries[1].roi: must satisfy 0 <= x0",
        ),
        (
            _broken(lambda r: r["database"].append("c#roi1.png")),
            "database[3]: 'c#roi1.png' must not contain",
        ),
        (
            _broken(lambda r: r["queries"][1].update(relevant=["scene/b1.png"])),
            "queries[1].relevant: lists only the query image 'scene/b1.png'",
        ),
        ([1, 2, 3], "JSON object"),
    ],
)
def test_malformed_benchmark_names_file_and_problem(tmp_path: Path, raw: Any, message: str) -> None:
    file = _write(tmp_path, raw)
    with pytest.raises(BenchmarkFormatError) as caught:
        load_benchmark(file)
    assert str(file) in str(caught.value)
    assert message in str(caught.value)
    assert isinstance(caught.value, ValueError)


def test_a_query_may_list_itself_among_other_relevant_images(tmp_path: Path) -> None:
    raw = _broken(lambda r: r["queries"][1].update(relevant=["scene/b1.png", "scene/a1.png"]))
    assert load_benchmark(_write(tmp_path, raw)).queries[1].relevant == (
        "scene/b1.png",
        "scene/a1.png",
    )
    alone = _broken(lambda r: r.update(queries_in_database=False))
    alone["queries"][1]["relevant"] = ["scene/b1.png"]  # not indexed: it is not left out
    assert load_benchmark(_write(tmp_path, alone, "apart")).queries[1].relevant == ("scene/b1.png",)


def test_not_json(tmp_path: Path) -> None:
    file = _write(tmp_path, "{ not json")
    with pytest.raises(BenchmarkFormatError, match="not valid JSON"):
        load_benchmark(file)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(BenchmarkFormatError, match="cannot read"):
        load_benchmark(tmp_path / "empty-folder" / "benchmark.json")
    (tmp_path / "no-json").mkdir()
    with pytest.raises(BenchmarkFormatError, match="cannot read"):
        load_benchmark(tmp_path / "no-json")
