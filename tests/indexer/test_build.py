"""The bulk job: finding images, building, re-running, failures, parallelism, resuming."""

from __future__ import annotations

import shutil
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from sqlalchemy import func, select

from indexer.build import (BuildOptions, BuildSummary, build_folder, build_index, extract_many, find_images,
                           train_index)
from indexer.features import Features
from indexer.indexing import Indexer, load_tree, save_tree
from indexer.weighting import WeightingOptions
from storage.index_store import IndexStore
from storage.schema import images
from synthetic_scenes import BUILD_OPTIONS, NUM_SCENES, copy_index, textured_scene, write_scenes

SCENE_IDS = [f"scene{i:02d}.png" for i in range(NUM_SCENES)]


def _duplicate_live_ids(store: IndexStore) -> list[str]:
    with store.engine.connect() as conn:
        return list(conn.execute(select(images.c.image_id).where(images.c.deleted.is_(False))
                                 .group_by(images.c.image_id).having(func.count() > 1)).scalars())


def _words_by_id(store: IndexStore) -> dict[str, np.ndarray]:
    records = {r.pk: r.image_id for r in store.list_images(limit=1000)}
    return {records[pk]: words for pk, words in store.iter_image_words()}


def _assert_each_file_indexed_once(store: IndexStore, ids: list[str]) -> None:
    assert store.count_images() == len(ids)
    assert store.live_image_ids() == set(ids)
    assert _duplicate_live_ids(store) == []


def _store_with_tree(path: Path, built: IndexStore) -> IndexStore:
    """An empty index sharing the built index's vocabulary (no training needed)."""
    store = IndexStore(path)
    save_tree(store, load_tree(built))
    return store


# -- finding images ---------------------------------------------------------------------
def test_find_images_walks_folders_and_skips_non_images(tmp_path):
    for name in ["a.png", "B.JPG", "sub/c.jpeg", "sub/deeper/d.tif", "sub/f.WebP", "x.gif", "y.bmp",
                 "z.ppm", "w.pgm", "t.tiff", "notes.txt", "data.json", "noext", "archive.png.zip",
                 ".hidden.png", ".cache/e.png", "sub/.git/g.jpg"]:
        path = tmp_path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"x")
    found = find_images(tmp_path)
    ids = [image_id for image_id, _ in found]
    assert ids == sorted(["a.png", "B.JPG", "sub/c.jpeg", "sub/deeper/d.tif", "sub/f.WebP", "x.gif",
                          "y.bmp", "z.ppm", "w.pgm", "t.tiff"])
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
    store, summary = built_index
    assert isinstance(summary, BuildSummary)
    assert (summary.indexed, summary.skipped, summary.failed, summary.trained) == (NUM_SCENES, 0, [], True)
    assert summary.seconds > 0
    _assert_each_file_indexed_once(store, SCENE_IDS)
    record = store.get_image("scene03.png")
    assert (record.width, record.height) == (320, 240) and record.num_features > 50
    assert Path(record.source_path) == scene_folder / "scene03.png"
    assert store.thumbnail("scene03.png")[:2] == b"\xff\xd8"
    tree = load_tree(store)
    assert tree.options == BUILD_OPTIONS.vocabulary and tree.num_words <= 64
    assert WeightingOptions.from_json(store.get_meta("weighting")) == BUILD_OPTIONS.weighting


def test_build_folder_leaves_a_prepared_index(built_index):
    store, _ = built_index
    assert store.num_segments() == 1
    assert store.get_meta("norms_generation") is not None
    tree = load_tree(store)
    df = store.all_document_frequencies(tree.num_words)
    expected = np.zeros(tree.num_words, np.int64)
    for _, words in store.iter_image_words():
        expected[np.unique(words)] += 1
    np.testing.assert_array_equal(df, expected)
    pks, _, l2, _ = store.image_norms()
    assert np.all(l2 > 0)


def test_a_rerun_indexes_nothing_and_writes_nothing(built_index, scene_folder, tmp_path):
    store = copy_index(built_index[0], tmp_path / "copy.sqlite")
    generation = store.generation()
    summary = build_folder(store, scene_folder, BUILD_OPTIONS, progress=False)
    assert (summary.indexed, summary.skipped, summary.failed, summary.trained) == (0, NUM_SCENES, [], False)
    assert store.generation() == generation
    _assert_each_file_indexed_once(store, SCENE_IDS)


def test_new_files_are_added_on_a_rerun(built_index, scene_folder, tmp_path):
    folder = shutil.copytree(scene_folder, tmp_path / "scenes")
    write_scenes(folder / "more", [40, 41])
    store = copy_index(built_index[0], tmp_path / "copy.sqlite")
    summary = build_folder(store, folder, BUILD_OPTIONS, progress=False)
    assert (summary.indexed, summary.skipped, summary.trained) == (2, NUM_SCENES, False)
    _assert_each_file_indexed_once(store, SCENE_IDS + ["more/scene40.png", "more/scene41.png"])
    assert store.num_segments() == 1


def test_undecodable_files_are_reported_and_do_not_abort(tmp_path):
    folder = tmp_path / "scenes"
    write_scenes(folder, range(4))
    (folder / "broken.jpg").write_text("this is not a JPEG")
    good = (folder / "scene00.png").read_bytes()
    (folder / "truncated.png").write_bytes(good[: len(good) // 3])
    (folder / "empty.webp").write_bytes(b"")
    store = IndexStore(tmp_path / "index.sqlite")
    options = replace(BUILD_OPTIONS, batch_size=2)
    summary = build_folder(store, folder, options, progress=False)
    assert summary.trained and summary.indexed == 4
    assert sorted(image_id for image_id, _ in summary.failed) == ["broken.jpg", "empty.webp", "truncated.png"]
    assert all(isinstance(reason, str) and reason for _, reason in summary.failed)
    _assert_each_file_indexed_once(store, [f"scene{i:02d}.png" for i in range(4)])
    # A re-run tries the bad files again (they are not indexed) and still does not abort.
    again = build_folder(store, folder, options, progress=False)
    assert (again.indexed, again.skipped, len(again.failed)) == (0, 4, 3)


def test_two_worker_processes_give_the_same_index(built_index, scene_folder, tmp_path):
    built = built_index[0]
    store = _store_with_tree(tmp_path / "parallel.sqlite", built)
    summary = build_folder(store, scene_folder, replace(BUILD_OPTIONS, workers=2, batch_size=3), progress=False)
    assert (summary.indexed, summary.failed, summary.trained) == (NUM_SCENES, [], False)
    _assert_each_file_indexed_once(store, SCENE_IDS)
    serial, parallel = _words_by_id(built), _words_by_id(store)
    assert set(serial) == set(parallel)
    for image_id in serial:
        np.testing.assert_array_equal(parallel[image_id], serial[image_id])


def test_resume_after_images_went_missing(built_index, scene_folder, tmp_path):
    """Batches of 2; some images disappear from the store (as if their batches had never
    committed); a re-run indexes exactly those, once."""
    store = _store_with_tree(tmp_path / "index.sqlite", built_index[0])
    options = replace(BUILD_OPTIONS, batch_size=2)
    first = build_folder(store, scene_folder, options, progress=False)
    assert first.indexed == NUM_SCENES
    missing = ["scene01.png", "scene04.png", "scene05.png"]
    for image_id in missing:
        assert store.delete_image(image_id)
    summary = build_folder(store, scene_folder, options, progress=False)
    assert (summary.indexed, summary.skipped, summary.failed) == (len(missing), NUM_SCENES - len(missing), [])
    _assert_each_file_indexed_once(store, SCENE_IDS)
    with store.engine.connect() as conn:  # every row ever written: 8 + the 3 re-indexed
        assert conn.execute(select(func.count()).select_from(images)).scalar_one() == NUM_SCENES + len(missing)
    assert store.num_segments() == 1


def test_resume_after_an_interrupted_run(built_index, scene_folder, tmp_path, monkeypatch):
    """The job is killed while writing its third batch: the first two batches stay
    committed, the third leaves nothing, and a re-run finishes the job."""
    store = _store_with_tree(tmp_path / "index.sqlite", built_index[0])
    options = replace(BUILD_OPTIONS, batch_size=2)
    calls = {"n": 0}
    original = Indexer.add_entries

    def interrupted(self, entries):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return original(self, entries)

    monkeypatch.setattr(Indexer, "add_entries", interrupted)
    with pytest.raises(KeyboardInterrupt):
        build_folder(store, scene_folder, options, progress=False)
    assert store.count_images() == 4 and store.live_image_ids() == set(SCENE_IDS[:4])
    monkeypatch.setattr(Indexer, "add_entries", original)

    summary = build_folder(store, scene_folder, options, progress=False)
    assert (summary.indexed, summary.skipped, summary.failed) == (4, 4, [])
    _assert_each_file_indexed_once(store, SCENE_IDS)
    with store.engine.connect() as conn:
        assert conn.execute(select(func.count()).select_from(images)).scalar_one() == NUM_SCENES
    again = build_folder(store, scene_folder, options, progress=False)
    assert (again.indexed, again.skipped) == (0, NUM_SCENES)


def test_build_index_without_files_or_vocabulary(tmp_path):
    with pytest.raises(ValueError):
        build_index(IndexStore(tmp_path / "index.sqlite"), [], BUILD_OPTIONS, progress=False)


def test_build_index_with_explicit_ids(built_index, scene_folder, tmp_path):
    store = _store_with_tree(tmp_path / "index.sqlite", built_index[0])
    files = [("first", scene_folder / "scene00.png"), ("second", scene_folder / "scene01.png")]
    summary = build_index(store, files, BUILD_OPTIONS, progress=False)
    assert summary.indexed == 2 and store.live_image_ids() == {"first", "second"}


def test_train_index_samples_a_seeded_subset(scene_folder, tmp_path):
    files = find_images(scene_folder)
    options = replace(BUILD_OPTIONS, train_images=3)
    trees = []
    for name in ("a", "b"):
        store = IndexStore(tmp_path / f"{name}.sqlite")
        trees.append(train_index(store, files, options, progress=False))
        np.testing.assert_array_equal(load_tree(store).centers, trees[-1].centers)
    np.testing.assert_array_equal(trees[0].centers, trees[1].centers)
    full = load_tree(IndexStore(tmp_path / "a.sqlite"))
    assert full.options == options.vocabulary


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
        results[0][0].keypoints, results[2][0].keypoints)


def test_scenes_are_distinct_and_textured():
    a, b = textured_scene(0), textured_scene(1)
    assert a.shape == (240, 320) and a.std() > 20 and not np.array_equal(a, b)


def test_an_in_process_build_leaves_opencv_threads_alone(built_index, scene_folder, tmp_path):
    """`workers=1` runs the worker initialiser in the caller's process, which must not
    leave OpenCV single-threaded for whatever the caller does next (queries, benchmarks)."""
    store = copy_index(built_index[0], tmp_path / "copy.sqlite")
    cv2.setNumThreads(3)
    build_folder(store, scene_folder, BUILD_OPTIONS, progress=False)
    assert cv2.getNumThreads() == 3

