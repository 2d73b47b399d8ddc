"""The small index the service tests search: the demo collection (scikit-image photos and
copies warped by known homographies) indexed with a vocabulary that trains in seconds."""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from viewfinder.indexer.build import BuildOptions, build_folder
from viewfinder.indexer.vocabulary import VocabularyOptions
from viewfinder.service.evaluation.demo_collection import (
    DemoCollection,
    DemoCollectionOptions,
    make_demo_collection,
)
from viewfinder.service.search.visual_index import VisualIndex
from viewfinder.storage.catalogue import ImageRecord

#: Photos of the test collection (a subset of the demo's, enough texture to verify).
TEST_PHOTOS = (
    "astronaut",
    "camera",
    "chelsea",
    "coffee",
    "coins",
    "hubble_deep_field",
    "immunohistochemistry",
    "moon",
    "page",
    "retina",
    "rocket",
)
#: 8**3 = 512 leaves trained on 10k descriptors: a few seconds, and distinctive enough for
#: RANSAC on shared words (with 4**3 = 64 words most warped copies verify with zero inliers).
TEST_VOCABULARY = VocabularyOptions(branching=8, depth=3, max_training_descriptors=10_000)


@dataclass(frozen=True)
class BuiltIndex:
    collection: DemoCollection
    path: Path  # shared by the tests, read-only: copy it before writing


def build_demo_index(root: Path) -> BuiltIndex:
    """Write the test collection under `root` and index its images in `root/index.sqlite`."""
    collection = make_demo_collection(root, DemoCollectionOptions(photos=TEST_PHOTOS))
    path = root / "index.sqlite"
    with VisualIndex.create(path) as index:
        summary = build_folder(
            index,
            collection.images_dir,
            BuildOptions(workers=1, vocabulary=TEST_VOCABULARY),
            progress=False,
        )
    assert summary.indexed == len(TEST_PHOTOS) and not summary.failed
    return BuiltIndex(collection, path)


def described_afresh(
    index: VisualIndex, built: BuiltIndex, name: str
) -> tuple[ImageRecord, np.ndarray, np.ndarray]:
    """The record of the indexed photo `name`, and the words and signatures of its features
    computed again from the photo file, as an upload of it would have them."""
    features = index.extract((built.collection.images_dir / name).read_bytes())
    tree = index.require_tree()
    words = tree.quantize(features.descriptors)
    signatures = tree.signatures(features.descriptors, words)
    record = index.get(name)
    assert record is not None and signatures is not None
    return record, words, signatures


def copy_index(source: Path, folder: Path) -> Path:
    """Copy an SQLite index (with its WAL file, if any) into `folder`."""
    folder.mkdir(parents=True, exist_ok=True)
    target = folder / source.name
    for suffix in ("", "-wal"):
        if Path(str(source) + suffix).exists():
            shutil.copyfile(str(source) + suffix, str(target) + suffix)
    return target
