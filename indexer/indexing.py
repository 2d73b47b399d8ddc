"""Turning images into index entries, one at a time or in batches.

`prepare_entry` is the pure step (bytes → features → words → `NewImage`), run in worker
processes by the bulk job; `Indexer` writes entries through `IndexStore`, keeps norms
consistent (`renormalise`) and merges posting segments (`compact`).
"""

from __future__ import annotations

from collections.abc import Sequence
import json
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

from indexer.decode import DecodeOptions
from indexer.features import FeatureOptions, Features, extract_features
from indexer.thumbnail import make_thumbnail
from indexer.vocabulary import VOCABULARY_FORMAT_VERSION, VocabularyTree
from indexer.weighting import WeightingOptions, bag_of_words, idf, vector_norms
from storage.catalogue import NewImage
from storage.index_store import IndexStore, IndexStoreError
from storage.vocabulary_store import VocabularyArtifact


@dataclass(frozen=True)
class IndexingOptions:
    """How images become entries."""

    features: FeatureOptions = FeatureOptions()  # decoding and SIFT
    thumbnails: bool = True  # keep a small JPEG per image for the web page
    thumbnail_side: int = 256  # px


def prepare_entry(image_id: str, data: bytes, tree: VocabularyTree,
                  options: IndexingOptions = IndexingOptions(), source_path: str | None = None,
                  metadata: dict[str, Any] | None = None) -> NewImage:
    """Decode, extract and quantise one image. Raises `ImageDecodeError` for bad bytes."""
    features = extract_features(data, options.features)
    return entry_from_features(image_id, features, tree, source_path, metadata,
                               make_thumbnail(data, options.thumbnail_side) if options.thumbnails else None)


def entry_from_features(image_id: str, features: Features, tree: VocabularyTree,
                        source_path: str | None = None, metadata: dict[str, Any] | None = None,
                        thumbnail_jpeg: bytes | None = None) -> NewImage:
    return NewImage(image_id=image_id, width=features.width, height=features.height,
                    keypoints=features.keypoints, words=tree.quantize(features.descriptors),
                    source_path=source_path, metadata=metadata or {}, thumbnail_jpeg=thumbnail_jpeg,
                    codes=tree.code.encode(features.descriptors) if tree.code is not None else None)


def save_tree(store: IndexStore, tree: VocabularyTree) -> None:
    store.save_vocabulary(VocabularyArtifact(tree.to_bytes(), VOCABULARY_FORMAT_VERSION,
                                             tree.num_words, asdict(tree.options)))


def load_tree(store: IndexStore) -> VocabularyTree | None:
    artifact = store.load_vocabulary()
    return VocabularyTree.from_bytes(artifact.data) if artifact else None


def entry_norms(store: IndexStore, entries: Sequence[NewImage],
                weighting: WeightingOptions) -> list[tuple[float, float]]:
    """`(l1, l2)` norm of each entry's weighted vector, with idf from the index's current
    document frequencies plus the entries' own (so a new word gets a finite weight)."""
    if not entries:
        return []
    num_images = store.count_images() + len(entries)
    bags = [bag_of_words(e.words) for e in entries]
    words = np.unique(np.concatenate([b[0] for b in bags] + [np.zeros(0, np.int64)]))
    df = store.document_frequencies(words)
    for w, _ in bags:
        df[np.searchsorted(words, w)] += 1
    word_idf = idf(df, num_images)
    return [vector_norms(tf, word_idf[np.searchsorted(words, w)], weighting) for w, tf in bags]


def renormalise(store: IndexStore, num_words: int, weighting: WeightingOptions) -> None:
    """Recompute every live image's norms from the current document frequencies."""
    word_idf = idf(store.all_document_frequencies(num_words), store.count_images())
    pks, l1, l2 = [], [], []
    for pk, words in store.iter_image_words():
        w, tf = bag_of_words(words)
        a, b = vector_norms(tf, word_idf[w], weighting)
        pks.append(pk), l1.append(a), l2.append(b)
    store.set_norms(np.array(pks, np.int64), np.array(l1), np.array(l2))


def features_to_json(options: FeatureOptions) -> str:
    return json.dumps(asdict(options))


def stored_feature_options(store: IndexStore, given: FeatureOptions = FeatureOptions()) -> FeatureOptions:
    """The extraction settings an index was built with (so queries match its images), with
    the caller's decoding limits (`max_pixels`, `min_side`) kept; `given` when none are stored."""
    text = store.get_meta("features")
    if text is None:
        return given
    raw = json.loads(text)
    decode = DecodeOptions(**{**raw.pop("decode"), "max_pixels": given.decode.max_pixels,
                              "min_side": given.decode.min_side})
    return FeatureOptions(**raw, decode=decode)


class Indexer:
    """Writes entries to an index whose vocabulary is trained (build → add → prepare)."""

    def __init__(self, store: IndexStore, options: IndexingOptions = IndexingOptions(),
                 weighting: WeightingOptions | None = None) -> None:
        self.store = store
        self.options = options
        tree = load_tree(store)
        if tree is None:
            raise IndexStoreError("the index has no vocabulary yet: train one first")
        self.tree = tree
        if store.get_meta("features") is None:
            store.set_meta("features", features_to_json(options.features))
        else:
            options = replace(options, features=stored_feature_options(store, options.features))
        self.options = options
        stored = store.get_meta("weighting")
        if stored is None:
            self.weighting = weighting or WeightingOptions()
            store.set_meta("weighting", self.weighting.to_json())
        else:
            self.weighting = WeightingOptions.from_json(stored)

    def add_bytes(self, image_id: str, data: bytes, metadata: dict[str, Any] | None = None,
                  source_path: str | None = None) -> NewImage:
        """Index one image now (replacing an image of the same id); returns its entry."""
        entry = prepare_entry(image_id, data, self.tree, self.options, source_path, metadata)
        self.add_entries([entry])
        return entry

    def add_entries(self, entries: Sequence[NewImage]) -> list[int]:
        """Write prepared entries in one transaction, with norms from the current df."""
        return self.store.add_images(entries, entry_norms(self.store, entries, self.weighting))

    def delete(self, image_id: str) -> bool:
        return self.store.delete_image(image_id)

    def renormalise(self) -> None:
        """Recompute every image's norms from the current document frequencies."""
        renormalise(self.store, self.tree.num_words, self.weighting)

    def prepare(self) -> None:
        """Make the index ready for fast queries: exact norms, one posting row per word."""
        self.renormalise()
        self.store.compact()
