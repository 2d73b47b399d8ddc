"""The evaluation's progress bars end at 100 %."""

from __future__ import annotations

from pathlib import Path

import pytest
from test_scale_benchmark import NUM_SCENES, write_benchmark

from viewfinder.indexer.indexing import IndexingOptions
from viewfinder.service.evaluation.benchmark import load_benchmark
from viewfinder.service.evaluation.evaluate import query_features


def test_the_query_features_bar_reaches_every_query(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    benchmark = load_benchmark(write_benchmark(tmp_path / "scenes"))
    features = query_features(
        [benchmark], tmp_path / "work", IndexingOptions(), workers=1, progress=True
    )
    assert len(features) == NUM_SCENES
    last = capsys.readouterr().err.replace("\r", "\n").strip().splitlines()[-1]
    assert last.startswith("query features: 100%") and f"{NUM_SCENES}/{NUM_SCENES}" in last
