"""The bulk job: finding images, building, re-running, failures, parallelism, resuming.

The job writes through a `BuildTarget`; here, as everywhere, that is a `VisualIndex`.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from sqlalchemy import Table, func, select
from synthetic_scenes import BUILD_OPTIONS, NUM_SCENES, copy_index, textured_scene, write_scenes
from threadpoolctl import threadpool_limits

from viewfinder.indexer.build import (
    BuildSummary,
    build_folder,
    build_index,
    extract_many,
    train_index,
)
from viewfinder.indexer.features import FeatureOptions, Features
from viewfinder.indexer.image_files import find_images
from viewfinder.indexer.indexing import IndexingOptions, IndexSettings
from viewfinder.indexer.weighting import frozen_idf, image_norms
from viewfinder.service.search.visual_index import VisualIndex
from viewfinder.storage.index_store import IndexStore
from viewfinder.storage.schema import images, keypoints, thumbnails

SCENE_IDS = [f"scene{i:02d}.png" for i in range(NUM_SCENES)]


@pytest.fixture
def new_index(index_location) -> Iterator[VisualIndex]:
    """An empty index, without a vocabulary, on each backend."""
    with VisualIndex.create(index_location) as index:
        yield index


def _duplicate_live_ids(store: IndexStore) -> list[str]:
    with store.engine.connect() as conn:
        return list(
            conn.execute(
                select(images.c.image_id)
                .where(images.c.deleted.is_(False))
                .group_by(images.c.image_id)
                .having(func.count() > 1)
            ).scalars()
        )


def _rows(store: IndexStore, table: Table) -> int:
    """Rows of `table`, live or deleted."""
    with store.engine.connect() as conn:
        return int(conn.execute(select(func.count()).select_from(table)).scalar_one())


def _words_by_id(store: IndexStore) -> dict[str, np.ndarray]:
    records = {r.pk: r.image_id for r in store.list_images(limit=1000)}
    return {records[pk]: words for pk, words in store.iter_image_words()}


def _assert_each_file_indexed_once(index: VisualIndex, ids: list[str]) -> None:
    store = index.store
    assert store.count_images() == len(ids)
    assert store.live_image_ids() == set(ids)
    assert _duplicate_live_ids(store) == []


def _index_with_tree(
    path: Path, built: VisualIndex, settings: IndexSettings | None = None
) -> VisualIndex:
    """An empty index sharing the built index's vocabulary (no training needed), recording
    `settings` (by default the built index's)."""
    index = VisualIndex.create(path)
    index.set_vocabulary(built.require_tree(), settings or built.settings)
    return index


# -- finding images ---------------------------------------------------------------------
def test_find_images_walks_folders_and_skips_non_images(tmp_path):
    for name in [
        "a.png",
        "B.JPG",
        "sub/c.jpeg",
        "sub/deeper/d.tif",
        "sub/f.WebP",
        "x.gif",
        "y.bmp",
        "z.ppm",
        "w.pgm",
        "t.tiff",
        "notes.txt",
        "data.json",
        "noext",
        "archive.png.zip",
        ".hidden.png",
        ".cache/e.png",
        "sub/.git/g.jpg",
    ]:
        path = tmp_path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"x")
    found = find_images(tmp_path)
    ids = [image_id for image_id, _ in found]
    assert ids == sorted(
        [
            "a.png",
            "B.JPG",
            "sub/c.jpeg",
            "sub/deeper/d.tif",
            "sub/f.WebP",
            "x.gif",
            "y.bmp",
            "z.ppm",
            "w.pgm",
            "t.tiff",
        ]
    )
    assert all(path == tmp_path / image_id for image_id, path in found)


def test_find_images_of_an_empty_folder(tmp_path):
    assert find_images(tmp_path) == []


def test_find_images_needs_a_folder(tmp_path):
    (tmp_path / "file.png").write_bytes(b"x")
    for bad in (tmp_path / "file.png", tmp_path / "missing"):
        with pytest.raises(NotADirectoryError):
            find_images(bad)


# -- building -------------------------------------------------------------------------------
def test_build_folder_indexes_every_image(built_index, scene_folder):
    index, summary = built_index
    assert isinstance(summary, BuildSummary)
    assert (summary.indexed, summary.skipped, summary.failed, summary.trained) == (
        NUM_SCENES,
        0,
        [],
        True,
    )
    assert summary.seconds > 0
    _assert_each_file_indexed_once(index, SCENE_IDS)
    record = index.get("scene03.png")
    assert (record.width, record.height) == (320, 240) and record.num_features > 50
    assert Path(record.source_path) == scene_folder / "scene03.png"
    assert index.thumbnail("scene03.png")[:2] == b"\xff\xd8"
    tree = index.tree
    assert tree.options == BUILD_OPTIONS.vocabulary and tree.num_words <= 64
    assert tree.code is not None and tree.code.dims == BUILD_OPTIONS.descriptor_code.dims
    codes = index.store.descriptor_codes([record.pk])[record.pk]
    assert codes.shape == (record.num_features, tree.code.width)
    # A new index records the build's settings, and keeps them (another opening sees them).
    expected = IndexSettings(BUILD_OPTIONS.indexing, BUILD_OPTIONS.weighting)
    assert index.settings == expected
    assert (
        IndexSettings.from_meta({key: index.store.get_meta(key) for key in IndexSettings.KEYS})
        == expected
    )


def test_build_folder_leaves_a_prepared_index(built_index):
    index, _ = built_index
    store = index.store
    assert store.num_segments() == 1 and not index.needs_prepare()
    num_words = index.tree.num_words
    df = store.all_document_frequencies(num_words)
    expected_df = np.zeros(num_words, np.int64)
    for _, words in store.iter_image_words():
        expected_df[np.unique(words)] += 1
    np.testing.assert_array_equal(df, expected_df)
    # The weighting was frozen over every image, and every image normalised with it.
    stored = store.stored_weighting()
    assert stored.num_images == NUM_SCENES and stored.generation <= store.generation()
    np.testing.assert_array_equal(stored.idf, frozen_idf(expected_df, NUM_SCENES, index.weighting))
    rows = store.image_rows()
    assert rows.pks.size == NUM_SCENES and not rows.deleted.any() and np.all(rows.norm_l2 > 0)
    words_of = dict(store.iter_image_words())
    for pk, l1, l2 in zip(rows.pks, rows.norm_l1, rows.norm_l2, strict=True):
        assert (l1, l2) == pytest.approx(
            image_norms(words_of[int(pk)], stored.idf, index.weighting)
        )


def test_a_rerun_indexes_nothing_and_writes_nothing(built_index, scene_folder, tmp_path):
    with copy_index(built_index[0], tmp_path / "copy.sqlite") as index:
        generation = index.store.generation()
        summary = build_folder(index, scene_folder, BUILD_OPTIONS, progress=False)
        assert (summary.indexed, summary.skipped, summary.failed, summary.trained) == (
            0,
            NUM_SCENES,
            [],
            False,
        )
        assert index.store.generation() == generation  # not even a prepare
        _assert_each_file_indexed_once(index, SCENE_IDS)


def test_new_files_are_added_on_a_rerun(built_index, scene_folder, tmp_path):
    folder = shutil.copytree(scene_folder, tmp_path / "scenes")
    write_scenes(folder / "more", [40, 41])
    with copy_index(built_index[0], tmp_path / "copy.sqlite") as index:
        summary = build_folder(index, folder, BUILD_OPTIONS, progress=False)
        assert (summary.indexed, summary.skipped, summary.trained) == (2, NUM_SCENES, False)
        _assert_each_file_indexed_once(index, SCENE_IDS + ["more/scene40.png", "more/scene41.png"])
        # The run ends with a prepare: one segment, weighting frozen over the new images too.
        assert index.store.num_segments() == 1 and not index.needs_prepare()
        assert index.store.stored_weighting().num_images == NUM_SCENES + 2


def test_undecodable_files_are_reported_and_do_not_abort(tmp_path, new_index):
    folder = tmp_path / "scenes"
    write_scenes(folder, range(4))
    (folder / "broken.jpg").write_text("this is not a JPEG")
    good = (folder / "scene00.png").read_bytes()
    (folder / "truncated.png").write_bytes(good[: len(good) // 3])
    (folder / "empty.webp").write_bytes(b"")
    options = replace(BUILD_OPTIONS, batch_size=2)
    summary = build_folder(new_index, folder, options, progress=False)
    assert summary.trained and summary.indexed == 4
    assert sorted(image_id for image_id, _ in summary.failed) == [
        "broken.jpg",
        "empty.webp",
        "truncated.png",
    ]
    assert all(isinstance(reason, str) and reason for _, reason in summary.failed)
    _assert_each_file_indexed_once(new_index, [f"scene{i:02d}.png" for i in range(4)])
    # A re-run tries the bad files again (they are not indexed) and still does not abort.
    again = build_folder(new_index, folder, options, progress=False)
    assert (again.indexed, again.skipped, len(again.failed)) == (0, 4, 3)


def test_two_worker_processes_give_the_same_index(built_index, scene_folder, index_location):
    built = built_index[0]
    with _index_with_tree(index_location, built) as index:
        summary = build_folder(
            index, scene_folder, replace(BUILD_OPTIONS, workers=2, batch_size=3), progress=False
        )
        assert (summary.indexed, summary.failed, summary.trained) == (NUM_SCENES, [], False)
        _assert_each_file_indexed_once(index, SCENE_IDS)
        serial, parallel = _words_by_id(built.store), _words_by_id(index.store)
        assert set(serial) == set(parallel)
        for image_id in serial:
            np.testing.assert_array_equal(parallel[image_id], serial[image_id])


def test_two_worker_processes_train_the_same_vocabulary(scene_folder, tmp_path, monkeypatch):
    """The workers fit the vocabulary's small k-means nodes: the tree of an in-process build
    (with the same OpenMP threads here: scikit-learn's larger nodes depend on them)."""
    import viewfinder.indexer.build as build_module
    from viewfinder.indexer import vocabulary_kmeans

    monkeypatch.setattr(vocabulary_kmeans, "_POOL_MIN_NODES", 1)
    tasks = []
    processes = build_module._Workers.processes

    def counting(self):
        pool_map = processes(self)
        return (
            None
            if pool_map is None
            else lambda fn, items: tasks.extend(items) or pool_map(fn, items)
        )

    monkeypatch.setattr(build_module._Workers, "processes", counting)
    # Loaded before the limit, so that it applies to its OpenMP.
    vocabulary_kmeans.import_kmeans("sklearn")
    trees = {}
    with threadpool_limits(limits=1):
        for workers in (1, 2):
            with VisualIndex.create(tmp_path / f"{workers}.sqlite") as index:
                summary = build_folder(
                    index, scene_folder, replace(BUILD_OPTIONS, workers=workers), progress=False
                )
                assert (summary.trained, summary.indexed) == (True, NUM_SCENES)
                trees[workers] = index.tree
            assert bool(tasks) == (workers == 2)
    for name in ("centers", "children", "words"):
        np.testing.assert_array_equal(getattr(trees[2], name), getattr(trees[1], name))


def test_an_existing_index_keeps_the_extraction_settings_it_records(
    built_index, scene_folder, index_location
):
    """The build extracts with the index's settings, not with the options it is given."""
    recorded = IndexSettings(
        IndexingOptions(features=FeatureOptions(max_keypoints=120), thumbnails=False),
        BUILD_OPTIONS.weighting,
    )
    asked = replace(
        BUILD_OPTIONS, indexing=IndexingOptions(features=FeatureOptions(max_keypoints=30))
    )
    with _index_with_tree(index_location, built_index[0], recorded) as index:
        summary = build_folder(index, scene_folder, asked, progress=False)
        assert summary.indexed == NUM_SCENES and not summary.trained
        assert index.settings == recorded
        counts = [r.num_features for r in index.store.list_images(limit=100)]
        assert max(counts) == 120 and min(counts) > 30  # the scenes have more than 120 features
        assert _rows(index.store, thumbnails) == 0


def test_resume_after_images_went_missing(built_index, scene_folder, index_location):
    """Batches of 2; some images disappear from the index (as if their batches had never
    committed); a re-run indexes exactly those, once, and its prepare purges the rows of
    the deleted ones."""
    with _index_with_tree(index_location, built_index[0]) as index:
        options = replace(BUILD_OPTIONS, batch_size=2)
        first = build_folder(index, scene_folder, options, progress=False)
        assert first.indexed == NUM_SCENES
        missing = ["scene01.png", "scene04.png", "scene05.png"]
        for image_id in missing:
            assert index.delete(image_id)
        assert (
            index.needs_prepare() and _rows(index.store, images) == NUM_SCENES
        )  # deleted, not purged yet
        summary = build_folder(index, scene_folder, options, progress=False)
        assert (summary.indexed, summary.skipped, summary.failed) == (
            len(missing),
            NUM_SCENES - len(missing),
            [],
        )
        _assert_each_file_indexed_once(index, SCENE_IDS)
        # 8 + the 3 re-indexed were written; the 3 deleted rows are gone with their keypoints.
        assert _rows(index.store, images) == _rows(index.store, keypoints) == NUM_SCENES
        assert index.store.num_segments() == 1 and not index.needs_prepare()


def test_resume_after_an_interrupted_run(built_index, scene_folder, index_location, monkeypatch):
    """The job is killed while writing its third batch: the first two batches stay
    committed, the third leaves nothing, and a re-run finishes the job."""
    index = _index_with_tree(index_location, built_index[0])
    options = replace(BUILD_OPTIONS, batch_size=2)
    calls = {"n": 0}
    original = VisualIndex.add_entries

    def interrupted(self, entries):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return original(self, entries)

    monkeypatch.setattr(VisualIndex, "add_entries", interrupted)
    with pytest.raises(KeyboardInterrupt):
        build_folder(index, scene_folder, options, progress=False)
    assert index.store.count_images() == 4 and index.live_image_ids() == set(SCENE_IDS[:4])
    assert index.store.stored_weighting() is None  # the killed run never prepared
    monkeypatch.setattr(VisualIndex, "add_entries", original)

    summary = build_folder(index, scene_folder, options, progress=False)
    assert (summary.indexed, summary.skipped, summary.failed) == (4, 4, [])
    _assert_each_file_indexed_once(index, SCENE_IDS)
    assert _rows(index.store, images) == NUM_SCENES
    assert index.store.stored_weighting().num_images == NUM_SCENES
    again = build_folder(index, scene_folder, options, progress=False)
    assert (again.indexed, again.skipped) == (0, NUM_SCENES)
    index.close()


def test_build_index_without_files_or_vocabulary(new_index):
    with pytest.raises(ValueError):
        build_index(new_index, [], BUILD_OPTIONS, progress=False)
    assert new_index.tree is None


def test_build_index_with_explicit_ids(built_index, scene_folder, index_location):
    with _index_with_tree(index_location, built_index[0]) as index:
        files = [("first", scene_folder / "scene00.png"), ("second", scene_folder / "scene01.png")]
        summary = build_index(index, files, BUILD_OPTIONS, progress=False)
        assert summary.indexed == 2 and index.live_image_ids() == {"first", "second"}


def test_ids_no_backend_can_store_fail_alone(built_index, scene_folder, index_location):
    with _index_with_tree(index_location, built_index[0]) as index:
        files = [
            ("bad\udcff.png", scene_folder / "scene00.png"),
            ("nul\x00.png", scene_folder / "scene01.png"),
            ("x" * 1025, scene_folder / "scene02.png"),
            ("good", scene_folder / "scene03.png"),
        ]
        summary = build_index(index, files, BUILD_OPTIONS, progress=False)
        assert summary.indexed == 1 and index.live_image_ids() == {"good"}
        failed = dict(summary.failed)
        assert set(failed) == {
            "bad\\udcff.png",
            "nul\x00.png",
            "x" * 1025,
        }  # printable: no lone surrogate
        assert all("cannot be an image id" in reason for reason in failed.values())
        for image_id in failed:
            image_id.encode("utf-8")


def test_visual_index_build_is_build_index(built_index, scene_folder, index_location):
    with _index_with_tree(index_location, built_index[0]) as index:
        summary = index.build(find_images(scene_folder), BUILD_OPTIONS, progress=False)
        assert (summary.indexed, summary.trained) == (NUM_SCENES, False)
        assert _words_by_id(index.store).keys() == set(SCENE_IDS) and not index.needs_prepare()


def test_train_index_samples_a_seeded_subset(scene_folder, tmp_path):
    files = find_images(scene_folder)
    options = replace(BUILD_OPTIONS, train_images=3)
    trees = []
    for name in ("a", "b"):
        with VisualIndex.create(tmp_path / f"{name}.sqlite") as index:
            trees.append(train_index(index, files, options, progress=False))
            np.testing.assert_array_equal(index.tree.centers, trees[-1].centers)
    np.testing.assert_array_equal(trees[0].centers, trees[1].centers)
    with VisualIndex.open(tmp_path / "a.sqlite") as reopened:
        np.testing.assert_array_equal(reopened.tree.centers, trees[0].centers)
        assert reopened.tree.options == options.vocabulary
        assert reopened.settings == IndexSettings(options.indexing, options.weighting)
        assert reopened.store.count_images() == 0


def test_extract_many_keeps_order_and_reports_errors(scene_folder, tmp_path):
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"nope")
    paths = [scene_folder / "scene02.png", bad, scene_folder / "scene00.png"]
    results = list(extract_many(paths, BUILD_OPTIONS.indexing, workers=1, progress=False))
    assert len(results) == 3
    assert isinstance(results[0][0], Features) and isinstance(results[2][0], Features)
    assert isinstance(results[1][0], str) and "ImageDecodeError" in results[1][0]
    assert all(seconds >= 0 for _, seconds in results)
    assert results[0][0].num_features != results[2][0].num_features or not np.array_equal(
        results[0][0].keypoints, results[2][0].keypoints
    )


def test_scenes_are_distinct_and_textured():
    a, b = textured_scene(0), textured_scene(1)
    assert a.shape == (240, 320) and a.std() > 20 and not np.array_equal(a, b)


def test_an_in_process_build_leaves_opencv_threads_alone(built_index, scene_folder, tmp_path):
    """`workers=1` runs the worker initialiser in the caller's process, which must not
    leave OpenCV single-threaded for whatever the caller does next (queries, benchmarks)."""
    with copy_index(built_index[0], tmp_path / "copy.sqlite") as index:
        cv2.setNumThreads(3)
        build_folder(index, scene_folder, BUILD_OPTIONS, progress=False)
        assert cv2.getNumThreads() == 3


# -- training: bounded memory, one extraction ------------------------------------------------
def test_training_keeps_a_per_image_quota_of_descriptors(scene_folder, new_index, monkeypatch):
    import viewfinder.indexer.build as build_module

    seen = {}
    original = build_module.train_vocabulary

    def spy(descriptors, options, progress=False, **kwargs):
        seen["count"] = descriptors.shape[0]
        return original(descriptors, options, progress, **kwargs)

    monkeypatch.setattr(build_module, "train_vocabulary", spy)
    budget = 800
    options = replace(
        BUILD_OPTIONS, vocabulary=replace(BUILD_OPTIONS.vocabulary, max_training_descriptors=budget)
    )
    sets = []
    original_sample = build_module._training_sample_one

    def sample_spy(item):
        result = original_sample(item)
        sets.append(result)
        return result

    monkeypatch.setattr(build_module, "_training_sample_one", sample_spy)
    build_folder(new_index, scene_folder, options, progress=False)
    quota = -(-budget // NUM_SCENES)
    assert len(sets) == NUM_SCENES and all(s.shape[0] <= quota for s in sets)
    assert any(s.shape[0] == quota for s in sets)  # scenes have more features than the quota
    assert seen["count"] <= budget


def test_a_collection_that_is_its_own_training_sample_is_extracted_once(
    built_index, scene_folder, tmp_path, monkeypatch
):
    """Training extracts every image; indexing then reuses those features: one
    extraction per image, and the same entries as extracting again."""
    import viewfinder.indexer.build as build_module

    calls = []
    original = build_module.extract_features

    def counting(data, options):
        calls.append(len(data))
        return original(data, options)

    monkeypatch.setattr(build_module, "extract_features", counting)
    monkeypatch.setattr("viewfinder.indexer.indexing.extract_features", counting)
    with VisualIndex.create(tmp_path / "once.sqlite") as once:
        summary = build_folder(once, scene_folder, BUILD_OPTIONS, progress=False)
        assert summary.trained and summary.indexed == NUM_SCENES
        assert len(calls) == NUM_SCENES
        assert once.store.thumbnail(SCENE_IDS[0])[:2] == b"\xff\xd8"  # thumbnails all the same
        with _index_with_tree(tmp_path / "again.sqlite", once) as again:
            build_folder(again, scene_folder, BUILD_OPTIONS, progress=False)
            assert len(calls) == 2 * NUM_SCENES  # without training: extracted while indexing
            reused, extracted = _words_by_id(once.store), _words_by_id(again.store)
    assert reused.keys() == extracted.keys() == set(SCENE_IDS)
    for image_id in reused:
        np.testing.assert_array_equal(reused[image_id], extracted[image_id])
