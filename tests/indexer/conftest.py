"""Fixtures of the indexer tests: scenes, a small vocabulary trained on them and one index
built over a folder of them (session-scoped: built once, read-only)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
from synthetic_scenes import (
    BUILD_OPTIONS,
    NUM_SCENES,
    SMALL_VOCABULARY,
    encode_png,
    textured_scene,
    write_scenes,
)
from threadpoolctl import threadpool_limits

from viewfinder.indexer.build import BuildSummary, build_folder
from viewfinder.indexer.features import extract_features
from viewfinder.indexer.vocabulary import VocabularyTree
from viewfinder.indexer.vocabulary_training import train_vocabulary
from viewfinder.service.search.visual_index import VisualIndex


@pytest.fixture(autouse=True)
def _restore_opencv_threads():
    """An in-process build sets OpenCV to one thread for good; undo it after each test."""
    threads = cv2.getNumThreads()
    yield
    cv2.setNumThreads(threads)


@pytest.fixture(autouse=True)
def _one_blas_thread():
    """k-means on tiny nodes is dominated by OpenMP/BLAS thread start-up and spin-waiting,
    catastrophically so on a busy machine; one thread keeps the tests fast and stable."""
    with threadpool_limits(limits=1):
        yield


@pytest.fixture(scope="session")
def scene_pngs() -> list[bytes]:
    return [encode_png(textured_scene(seed)) for seed in range(NUM_SCENES)]


@pytest.fixture(scope="session")
def small_tree(scene_pngs) -> VocabularyTree:
    """A 4 × 3 vocabulary tree trained on the scenes' RootSIFT descriptors."""
    descriptors = np.concatenate([extract_features(data).descriptors for data in scene_pngs])
    with threadpool_limits(limits=1):
        return train_vocabulary(descriptors, SMALL_VOCABULARY)


@pytest.fixture(scope="session")
def scene_folder(tmp_path_factory) -> Path:
    """`NUM_SCENES` PNG scenes; read-only (copy it before changing it)."""
    folder = tmp_path_factory.mktemp("scenes")
    write_scenes(folder, range(NUM_SCENES))
    return folder


@pytest.fixture(scope="session")
def built_index(tmp_path_factory, scene_folder) -> Iterator[tuple[VisualIndex, BuildSummary]]:
    """`(index, summary)` of `build_folder(scene_folder)` on a new index; read-only (see
    `copy_index`)."""
    index = VisualIndex.create(tmp_path_factory.mktemp("built") / "index.sqlite")
    threads = cv2.getNumThreads()
    with threadpool_limits(limits=1):
        summary = build_folder(index, scene_folder, BUILD_OPTIONS, progress=False)
    cv2.setNumThreads(threads)
    yield index, summary
    index.close()
