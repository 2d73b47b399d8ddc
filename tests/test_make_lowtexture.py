"""`benchmarks/make_lowtexture.py`: a tiny low-texture benchmark, valid, seeded, and with
each query's homography putting the object where the query shows it."""

from __future__ import annotations

import json
from pathlib import Path
from types import ModuleType

import cv2
import numpy as np
import pytest
from benchmark_scripts import load_script

from viewfinder.service.evaluation.benchmark import Benchmark, load_benchmark

SIZES = {"num_objects": 4, "queries_per_object": 1, "num_distractors": 3}


@pytest.fixture(scope="module")
def script() -> ModuleType:
    return load_script("make_lowtexture")


@pytest.fixture(scope="module")
def tiny(script: ModuleType, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return script.make_benchmark(tmp_path_factory.mktemp("lowtexture"), seed=3, **SIZES)


def _files(folder: Path) -> dict[str, bytes]:
    return {
        p.relative_to(folder).as_posix(): p.read_bytes() for p in folder.rglob("*") if p.is_file()
    }


def test_the_benchmark_loads_with_its_counts(tiny: Path, script: ModuleType) -> None:
    benchmark = load_benchmark(tiny)
    objects = [f"objects/{i:03d}.png" for i in range(4)]
    distractors = [f"distractor/{i:03d}.png" for i in range(3)]
    assert list(benchmark.database) == objects + distractors
    assert [q.relevant for q in benchmark.queries] == [(o,) for o in objects]
    assert [q.image for q in benchmark.queries] == [f"queries/{i:03d}-0.jpg" for i in range(4)]
    assert [(h.src, h.dst) for h in benchmark.homographies] == [
        (q.relevant[0], q.image) for q in benchmark.queries
    ]
    kinds = json.loads(tiny.read_text())["kinds"]
    assert sorted(kinds) == sorted(benchmark.database)
    assert set(kinds.values()) <= set(script.KINDS)
    for name in benchmark.database:
        assert 400 <= max(cv2.imread(str(benchmark.image_path(name))).shape[:2]) <= 640


def test_the_same_seed_writes_the_same_bytes(
    tiny: Path, script: ModuleType, tmp_path: Path
) -> None:
    again = script.make_benchmark(tmp_path / "again", seed=3, **SIZES)
    assert _files(again.parent) == _files(tiny.parent)
    other = script.make_benchmark(tmp_path / "other", seed=4, **SIZES)
    assert _files(other.parent)["objects/000.png"] != _files(tiny.parent)["objects/000.png"]


def _misfit(benchmark: Benchmark, src: str, dst: str, H: np.ndarray) -> float:
    """RMS grey levels of the query, over the object's drawn pixels mapped there by `H`,
    about the best affine function of the object's colour (the query's brightness and
    contrast change is affine)."""
    obj = cv2.imread(str(benchmark.image_path(src)))
    query = cv2.imread(str(benchmark.image_path(dst)))
    drawn = (np.abs(obj.astype(int) - obj[0, 0].astype(int)).max(axis=2) > 40).astype(np.uint8)
    drawn = cv2.erode(drawn, np.ones((9, 9), np.uint8))
    ys, xs = np.nonzero(drawn)
    mapped = cv2.perspectiveTransform(np.stack([xs, ys], 1)[None].astype(np.float64), H)[0]
    inside = (
        (mapped >= 0).all(1)
        & (mapped[:, 0] < query.shape[1] - 1)
        & (mapped[:, 1] < query.shape[0] - 1)
    )
    seen = query[np.round(mapped[inside, 1]).astype(int), np.round(mapped[inside, 0]).astype(int)]
    model = np.hstack([obj[ys[inside], xs[inside]].astype(float), np.ones((inside.sum(), 1))])
    residual = seen - model @ np.linalg.lstsq(model, seen, rcond=None)[0]
    return float(np.sqrt((residual**2).mean()))


def test_each_homography_puts_the_object_inside_the_query_where_it_is_shown(tiny: Path) -> None:
    benchmark = load_benchmark(tiny)
    for pair in benchmark.homographies:
        h, w = cv2.imread(str(benchmark.image_path(pair.src))).shape[:2]
        qh, qw = cv2.imread(str(benchmark.image_path(pair.dst))).shape[:2]
        assert {(qw, qh)} <= {(640, 480), (480, 640)}
        corners = np.array([[[0, 0], [w, 0], [w, h], [0, h]]], np.float64)
        mapped = cv2.perspectiveTransform(corners, pair.H)[0]
        assert (mapped >= -1e-6).all() and (mapped <= [qw + 1e-6, qh + 1e-6]).all(), pair.dst
        extent = mapped.max(axis=0) - mapped.min(axis=0)
        assert max(extent[0] / qw, extent[1] / qh) >= 0.4 - 1e-6, pair.dst
        true = _misfit(benchmark, pair.src, pair.dst, pair.H)
        shifted = np.array([[1, 0, 0.3 * extent[0]], [0, 1, 0.3 * extent[1]], [0, 0, 1]]) @ pair.H
        assert true < 25 and 1.25 * true < _misfit(benchmark, pair.src, pair.dst, shifted), pair.dst
