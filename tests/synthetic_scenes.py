"""Synthetic textured scenes and small-index helpers for the indexer and service tests."""

from __future__ import annotations

import sqlite3
from contextlib import closing
from pathlib import Path

import cv2
import numpy as np

from viewfinder.indexer.build import BuildOptions
from viewfinder.indexer.vocabulary import VocabularyOptions
from viewfinder.service.search.visual_index import VisualIndex
from viewfinder.storage.database import sqlite_file
from viewfinder.storage.index_store import IndexStore

NUM_SCENES = 8
SCENE_SIZE = (320, 240)  # width, height px
SMALL_VOCABULARY = VocabularyOptions(branching=4, depth=3, seed=0)
#: Small, fast builds in this process.
BUILD_OPTIONS = BuildOptions(workers=1, vocabulary=SMALL_VOCABULARY)


def textured_scene(seed: int, size: tuple[int, int] = SCENE_SIZE) -> np.ndarray:
    """A `(H, W) uint8` image full of corners and blobs: smooth noise plus random shapes."""
    w, h = size
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.integers(0, 256, (h // 8, w // 8)).astype(np.uint8), (0, 0), 1)
    img = cv2.resize(img, (w, h), interpolation=cv2.INTER_CUBIC)
    for _ in range(40):
        c = int(rng.integers(0, 256))
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        kind = rng.integers(3)
        if kind == 0:
            cv2.circle(img, (x, y), int(rng.integers(3, 25)), c, -1)
        elif kind == 1:
            cv2.rectangle(
                img, (x, y), (x + int(rng.integers(5, 40)), y + int(rng.integers(5, 40))), c, -1
            )
        else:
            cv2.line(
                img,
                (x, y),
                (int(rng.integers(0, w)), int(rng.integers(0, h))),
                c,
                int(rng.integers(1, 4)),
            )
    return img


def encode_png(image: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", image)
    assert ok
    return data.tobytes()


def write_scenes(folder: Path, seeds, prefix: str = "scene") -> list[Path]:
    """Write `textured_scene(seed)` as `{prefix}{seed:02d}.png` for each seed."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for seed in seeds:
        path = folder / f"{prefix}{seed:02d}.png"
        path.write_bytes(encode_png(textured_scene(seed)))
        paths.append(path)
    return paths


def copy_index(source: VisualIndex | IndexStore, target: Path) -> VisualIndex:
    """A private copy of an SQLite index (online backup, so the WAL is included), opened."""
    store = source.store if isinstance(source, VisualIndex) else source
    path = sqlite_file(store.url)
    if path is None:
        raise ValueError(f"copy_index copies SQLite files only, not {store.display_url}")
    with closing(sqlite3.connect(path)) as src, closing(sqlite3.connect(target)) as dst:
        src.backup(dst)
    return VisualIndex.open(target)
