"""`viewfinder bench scale`: a benchmark's index among synthetic distractors built from real
RootSIFT descriptors, reused on a re-run, refused for another configuration."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from synthetic_scenes import BUILD_OPTIONS, encode_png, textured_scene, write_scenes
from typer.testing import CliRunner

from viewfinder.indexer.features import extract_features
from viewfinder.indexer.indexing import IndexingOptions
from viewfinder.service.cli import app
from viewfinder.service.evaluation.distractor_pool import demo_pool
from viewfinder.service.evaluation.distractors import (
    DistractorOptions,
    DistractorPool,
    distractor_entry,
    distractor_features,
    distractor_id,
    generate_distractors,
)
from viewfinder.service.evaluation.scale_benchmark import ScaleBenchmarkOptions, run_scale_benchmark
from viewfinder.service.evaluation.scale_report import format_summary
from viewfinder.service.search.query import OPTIONAL_STAGES, STAGES, SearchOptions
from viewfinder.service.search.verification import VerifyMode
from viewfinder.service.search.visual_index import VisualIndex

NUM_SCENES = 5
NUM_DISTRACTORS = 40
#: Small pool views, so that the test pool extracts in a second or two.
TEST_DISTRACTORS = DistractorOptions(pool_views=8, pool_max_side=(240, 420), images_per_task=7)
OPTIONS = ScaleBenchmarkOptions(
    num_distractors=NUM_DISTRACTORS,
    seed=3,
    build=BUILD_OPTIONS,
    distractors=TEST_DISTRACTORS,
    search=SearchOptions(top_k=100, verify=VerifyMode.RANSAC),
)


def write_benchmark(root: Path) -> Path:
    """Scenes `db/scene0i.png` and, as queries, perspective-warped copies with their
    homographies (`db → queries`)."""
    write_scenes(root / "db", range(NUM_SCENES))
    (root / "queries").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    queries, pairs = [], []
    for seed in range(NUM_SCENES):
        h, w = textured_scene(seed).shape
        corners = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
        moved = (corners + rng.uniform(-20, 20, (4, 2))).astype(np.float32)
        H = cv2.getPerspectiveTransform(corners, moved)
        warped = cv2.warpPerspective(textured_scene(seed), H, (w, h), borderValue=128)
        (root / "queries" / f"q{seed:02d}.png").write_bytes(encode_png(warped))
        queries.append(
            {"image": f"queries/q{seed:02d}.png", "relevant": [f"db/scene{seed:02d}.png"]}
        )
        pairs.append(
            {"src": f"db/scene{seed:02d}.png", "dst": f"queries/q{seed:02d}.png", "H": H.tolist()}
        )
    file = root / "benchmark.json"
    file.write_text(
        json.dumps(
            {
                "name": "scenes",
                "database": [f"db/scene{s:02d}.png" for s in range(NUM_SCENES)],
                "queries": queries,
                "queries_in_database": False,
                "homographies": pairs,
            }
        )
    )
    return file


@pytest.fixture(scope="module")
def bench(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_benchmark(tmp_path_factory.mktemp("bench") / "scenes")


@pytest.fixture(scope="module")
def pool(tmp_path_factory: pytest.TempPathFactory) -> DistractorPool:
    return demo_pool(
        3, IndexingOptions(), tmp_path_factory.mktemp("pool"), TEST_DISTRACTORS, workers=1
    )


@pytest.fixture(scope="module")
def first_run(bench: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    workdir = tmp_path_factory.mktemp("scale")
    return workdir, run_scale_benchmark([bench], workdir, OPTIONS, progress=False)


def test_the_index_holds_the_benchmark_images_and_the_distractors(
    first_run: tuple[Path, dict],
) -> None:
    workdir, report = first_run
    with VisualIndex.open(workdir / "index.sqlite") as index:
        ids = index.live_image_ids()
    expected = {f"scenes/db/scene{s:02d}.png" for s in range(NUM_SCENES)}
    expected |= {f"distractor/3/{i}" for i in range(NUM_DISTRACTORS)}
    assert ids == expected
    assert report["num_images"] == NUM_SCENES + NUM_DISTRACTORS
    assert report["num_distractors"] == NUM_DISTRACTORS


def test_stored_distractors_have_pool_counts_random_geometry_codes_and_thumbnails(
    first_run: tuple[Path, dict],
) -> None:
    workdir, report = first_run
    counts = report["build_seconds"]["detail"]["distractors"]["pool_feature_counts"]
    with VisualIndex.open(workdir / "index.sqlite") as index:
        records = {r.image_id: r for r in index.page(0, 1000)[0]}
        distractors = [r for r in records.values() if r.image_id.startswith("distractor/")]
        assert len(distractors) == NUM_DISTRACTORS
        num_features = np.array([r.num_features for r in distractors])
        assert num_features.min() >= counts["min"] and num_features.max() <= counts["max"]
        assert len(set(num_features.tolist())) > 1  # drawn, not one constant
        geometry, _ = index.store.keypoints([distractors[0].pk])[distractors[0].pk]
        assert geometry.shape == (distractors[0].num_features, 4)
        assert (geometry[:, 0] >= 0).all() and (geometry[:, 0] <= distractors[0].width).all()
        assert (geometry[:, 2] >= 1.9).all() and (geometry[:, 2] <= 60.1).all()
        thumb = index.thumbnail(distractors[0].image_id)
        assert (
            thumb is not None and thumb[:2] == b"\xff\xd8" and len(thumb) > 2000
        )  # a real-sized JPEG
        assert index.store.descriptor_codes([distractors[0].pk])[distractors[0].pk].shape == (
            distractors[0].num_features,
            index.require_tree().code.width,
        )


def test_distractor_descriptors_are_noisy_pool_rows_of_unit_norm(pool: DistractorPool) -> None:
    assert pool.counts.size == TEST_DISTRACTORS.pool_views
    np.testing.assert_allclose(np.linalg.norm(pool.descriptors, axis=1), 1.0, atol=1e-4)
    drawn = [
        distractor_features(np.random.default_rng(i), pool, TEST_DISTRACTORS) for i in range(30)
    ]
    for f in drawn:
        assert f.descriptors.dtype == np.float32 and f.descriptors.shape == (f.num_features, 128)
        np.testing.assert_allclose(np.linalg.norm(f.descriptors, axis=1), 1.0, atol=1e-5)
        assert (f.descriptors >= 0).all()
        assert f.num_features in set(pool.counts.tolist())
    # Each row is a pool row plus noise of about σ per dimension: its nearest pool row is close.
    d = drawn[0].descriptors[:50]
    nearest = np.sqrt(np.maximum(2 - 2 * (d @ pool.descriptors.T).max(axis=1), 0))
    assert np.median(nearest) < 0.02 * np.sqrt(128) * 1.5


def test_the_same_seed_gives_the_same_distractors_whatever_the_workers(
    first_run: tuple[Path, dict], pool: DistractorPool
) -> None:
    workdir, _ = first_run
    with VisualIndex.open(workdir / "index.sqlite") as index:
        tree = index.require_tree()
        record = index.get(distractor_id(3, 11))
        stored_geometry, stored_words = index.store.keypoints([record.pk])[record.pk]
    one = [
        e
        for group in generate_distractors(
            range(15), 3, pool, tree, IndexingOptions(), TEST_DISTRACTORS, 1
        )
        for e in group
    ]
    two = [
        e
        for group in generate_distractors(
            range(15), 3, pool, tree, IndexingOptions(), TEST_DISTRACTORS, 2
        )
        for e in group
    ]
    assert [e.image_id for e in one] == [distractor_id(3, i) for i in range(15)]
    for a, b in zip(one, two, strict=True):
        np.testing.assert_array_equal(a.words, b.words)
        np.testing.assert_array_equal(a.keypoints, b.keypoints)
        assert a.thumbnail_jpeg == b.thumbnail_jpeg
        np.testing.assert_array_equal(a.signatures, b.signatures)
    np.testing.assert_array_equal(one[11].words, stored_words)  # as written by the run
    # Positions are stored to 1/65535 of the largest coordinate.
    np.testing.assert_allclose(
        one[11].keypoints[:, :2],
        stored_geometry[:, :2],
        atol=float(one[11].keypoints[:, :2].max()) / 65535,
    )
    other = distractor_entry(4, 11, pool, tree, IndexingOptions(), TEST_DISTRACTORS)
    assert len(other.words) != len(one[11].words) or not np.array_equal(other.words, one[11].words)


def test_the_report_has_the_eval_layout_and_the_scale_figures(first_run: tuple[Path, dict]) -> None:
    _, report = first_run
    metrics = report["benchmarks"]["scenes"]
    for stage in ("bow", "verified"):
        assert {
            "mAP",
            "precision_at_1",
            "recall_at_10",
            "ns_score",
            "num_queries",
            "homography_within_5px",
        } <= set(metrics[stage])
    assert metrics["verified"]["num_pairs"] == NUM_SCENES
    assert set(STAGES) - set(OPTIONAL_STAGES) <= set(report["timing_ms"]) <= set(STAGES)
    assert all({"p50", "p95"} == set(v) for v in report["timing_ms"].values())
    assert (
        report["settings"]["verify"] == "ransac"
        and report["settings"]["num_distractors"] == NUM_DISTRACTORS
    )
    sizes = report["index_bytes"]
    assert sizes["method"] == "dbstat"
    assert {"images", "keypoints", "descriptor_codes", "thumbnails", "postings"} <= set(
        sizes["tables"]
    )
    assert 0 < sum(sizes["tables"].values()) <= sizes["total"]
    per = report["bytes_per_image"]
    assert per["total"] == pytest.approx(sizes["total"] / report["num_images"])
    assert per["tables"]["descriptor_codes"] > 32 * 50  # 32 bytes per feature, real feature counts
    build = report["build_seconds"]
    assert build["built_now"] and build["trained_vocabulary"]
    assert build["total"] == pytest.approx(build["benchmark_images"] + build["distractors"])
    assert 0 < build["distractor_share"] < 1
    assert build["detail"]["distractors"]["images_per_s"] > 0
    assert report["peak_rss_mb"]["self"] > 0
    assert "distractors" in format_summary(report)


def test_queries_still_find_their_images_among_distractors(first_run: tuple[Path, dict]) -> None:
    _, report = first_run
    verified = report["benchmarks"]["scenes"]["verified"]
    assert verified["precision_at_1"] == 1.0
    assert verified["homography_within_5px"] >= 0.8


def test_a_rerun_reuses_the_index_and_gives_the_same_figures(
    bench: Path, first_run: tuple[Path, dict]
) -> None:
    workdir, report = first_run
    with VisualIndex.open(workdir / "index.sqlite") as index:
        generation = index.store.generation()
    cached = sorted(p.name for p in (workdir / "query-features").iterdir())
    again = run_scale_benchmark([bench], workdir, OPTIONS, progress=False)
    with VisualIndex.open(workdir / "index.sqlite") as index:
        assert index.store.generation() == generation  # nothing written
    assert sorted(p.name for p in (workdir / "query-features").iterdir()) == cached
    assert again["benchmarks"] == report["benchmarks"]
    assert again["num_images"] == report["num_images"]
    assert again["index_bytes"]["tables"] == report["index_bytes"]["tables"]
    assert again["build_seconds"]["built_now"] is False
    assert again["build_seconds"]["total"] == report["build_seconds"]["total"]  # the recorded build


@pytest.mark.parametrize(
    "change",
    [
        {"seed": 4},
        {"num_distractors": NUM_DISTRACTORS + 1},
        {"num_distractors": NUM_DISTRACTORS - 1},
    ],
)
def test_another_seed_or_count_in_the_same_workdir_is_refused(
    bench: Path, first_run: tuple[Path, dict], change: dict
) -> None:
    workdir, _ = first_run
    with VisualIndex.open(workdir / "index.sqlite") as index:
        generation = index.store.generation()
    with pytest.raises(ValueError, match="use a new --workdir"):
        run_scale_benchmark([bench], workdir, replace(OPTIONS, **change), progress=False)
    with VisualIndex.open(workdir / "index.sqlite") as index:
        assert index.store.generation() == generation


def test_an_index_holding_other_images_is_refused(bench: Path, tmp_path: Path) -> None:
    with VisualIndex.create(tmp_path / "index.sqlite") as index:
        index.build(
            [("elsewhere/a.png", write_scenes(tmp_path / "x", [7])[0])],
            BUILD_OPTIONS,
            progress=False,
        )
    with pytest.raises(ValueError, match="other images .*'elsewhere/a.png'.*use a new --workdir"):
        run_scale_benchmark([bench], tmp_path, OPTIONS, progress=False)


def test_the_index_may_live_elsewhere_even_in_postgresql(
    bench: Path, first_run: tuple[Path, dict], tmp_path: Path, postgres_url: str
) -> None:
    report = run_scale_benchmark([bench], tmp_path / "work", OPTIONS, False, postgres_url)
    assert not (tmp_path / "work" / "index.sqlite").exists()
    assert report["index"]["backend"] == "postgresql"
    assert report["index"]["images"] == first_run[1]["index"]["images"]
    assert report["benchmarks"] == first_run[1]["benchmarks"]  # the same index, elsewhere


def test_distractors_from_a_folder_of_photos(bench: Path, tmp_path: Path) -> None:
    photos = tmp_path / "photos"
    write_scenes(photos, range(20, 24), prefix="other")
    options = replace(OPTIONS, num_distractors=6, distractor_images=photos)
    report = run_scale_benchmark([bench], tmp_path / "work", options, progress=False)
    assert report["num_images"] == NUM_SCENES + 6
    assert report["settings"]["distractor_source"] == str(photos.resolve())
    counts = {
        extract_features((photos / f"other{s}.png").read_bytes()).num_features
        for s in range(20, 24)
    }
    with VisualIndex.open(tmp_path / "work" / "index.sqlite") as index:
        assert {index.get(distractor_id(3, i)).num_features for i in range(6)} <= counts
    with pytest.raises(ValueError, match="must not hold benchmark images"):
        run_scale_benchmark(
            [bench],
            tmp_path / "work2",
            replace(options, distractor_images=bench.parent / "db"),
            progress=False,
        )


def test_the_command_prints_a_summary_and_writes_the_report(bench: Path, tmp_path: Path) -> None:
    report = tmp_path / "r.json"
    photos = tmp_path / "photos"
    write_scenes(photos, range(20, 23), prefix="other")
    result = CliRunner().invoke(
        app,
        [
            "bench",
            "scale",
            str(bench),
            "--distractors",
            "5",
            "--workdir",
            str(tmp_path / "w"),
            "--report",
            str(report),
            "--verify",
            "hough",
            "--seed",
            "1",
            "--workers",
            "1",
            "--distractor-images",
            str(photos),
            "-q",
        ],
    )
    assert result.exit_code == 0, result.output
    written = json.loads(report.read_text())
    assert written["num_images"] == NUM_SCENES + 5 and written["settings"]["verify"] == "hough"
    assert "scenes" in result.output and "bytes" not in result.output.splitlines()[0]
    again = CliRunner().invoke(
        app,
        [
            "bench",
            "scale",
            str(bench),
            "--distractors",
            "6",
            "--workdir",
            str(tmp_path / "w"),
            "--report",
            str(report),
            "--seed",
            "1",
            "--workers",
            "1",
            "--distractor-images",
            str(photos),
            "-q",
        ],
    )
    assert again.exit_code == 2 and "use a new --workdir" in again.output


def test_real_photos_are_indexed_as_themselves_and_views_fill_the_count(tmp_path: Path) -> None:
    """`--as-photos`: the folder's photos join the index under `distractor/<path>`, seeded
    perturbed views of them make up the rest of the count, and the report says which."""
    file = write_benchmark(tmp_path / "bench")
    photos = tmp_path / "photos"
    write_scenes(photos / "a", range(40, 43))
    for vocabulary_from in ("collection", "benchmarks"):
        options = replace(
            OPTIONS,
            num_distractors=5,
            distractor_images=photos,
            as_photos=True,
            vocabulary_from=vocabulary_from,
        )
        workdir = tmp_path / f"work-{vocabulary_from}"
        report = run_scale_benchmark([file], workdir, options, progress=False)
        settings = report["settings"]
        assert settings["distractors"] == "photos"
        assert settings["vocabulary_from"] == vocabulary_from
        assert (settings["num_photos"], settings["num_views"]) == (3, 2)
        assert settings["distractor_features_per_image"]["min"] > 0
        with VisualIndex.open(workdir / "index.sqlite") as index:
            ids = index.live_image_ids()
        assert {f"distractor/a/scene{s:02d}.png" for s in range(40, 43)} <= ids
        assert sum(i.startswith("distractor/view-") for i in ids) == 2
        assert report["num_images"] == NUM_SCENES + 5
        assert report["benchmarks"]["scenes"]["verified"]["precision_at_1"] == 1.0
    # A re-run reuses the index and the views; the same views come out of the same seed.
    again = run_scale_benchmark([file], workdir, options, progress=False)
    assert again["index"]["built_now"] == 0


def test_perturbed_views_are_seeded_and_within_their_ranges() -> None:
    from viewfinder.service.evaluation.real_distractors import ViewOptions, perturbed_view

    image = cv2.cvtColor(textured_scene(7), cv2.COLOR_GRAY2BGR)
    one = perturbed_view(image, np.random.default_rng(5), ViewOptions())
    assert one == perturbed_view(image, np.random.default_rng(5), ViewOptions())
    assert one != perturbed_view(image, np.random.default_rng(6), ViewOptions())
    view = cv2.imdecode(np.frombuffer(one, np.uint8), cv2.IMREAD_COLOR)
    h, w = image.shape[:2]
    # At most 1.3 times the side (corner shifts), at least 0.6 · √0.7 · 0.7 of it.
    assert 0.29 * w <= view.shape[1] <= 1.3 * w and 0.29 * h <= view.shape[0] <= 1.3 * h
