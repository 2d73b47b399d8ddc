"""Turning images into index entries, and the settings an index records for that.

`prepare_entry` is the pure step (bytes → features → words → `NewImage`), run in worker
processes by the bulk job and by the service for single adds. `IndexSettings` is what an
index records with its vocabulary (how images are extracted, thumbnailed and weighted), so
that every later add and every query treats images exactly as the index's images were.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, replace
from typing import Any

from viewfinder.indexer.decode import DecodeOptions
from viewfinder.indexer.features import FeatureOptions, Features, extract_features
from viewfinder.indexer.keypoint_geometry import geometry_codes
from viewfinder.indexer.thumbnail import THUMBNAIL_SIDE, make_thumbnail
from viewfinder.indexer.vocabulary import VocabularyTree
from viewfinder.indexer.weighting import WeightingOptions
from viewfinder.storage.catalogue import NewImage


@dataclass(frozen=True)
class IndexingOptions:
    """How images become entries."""

    features: FeatureOptions = FeatureOptions()  # decoding and SIFT
    thumbnails: bool = True  # keep a small JPEG per image for the web page
    thumbnail_side: int = THUMBNAIL_SIDE  # px


@dataclass(frozen=True)
class IndexSettings:
    """What an index records when its vocabulary is stored, as `meta` values."""

    indexing: IndexingOptions = IndexingOptions()
    weighting: WeightingOptions = WeightingOptions()

    #: The `meta` keys, one per field.
    KEYS = ("indexing", "weighting")

    def to_meta(self) -> dict[str, str]:
        return {
            "indexing": json.dumps(asdict(self.indexing)),
            "weighting": self.weighting.to_json(),
        }

    @classmethod
    def from_meta(cls, values: Mapping[str, str | None]) -> IndexSettings:
        """Parse what `to_meta` wrote; a missing key gives that field's defaults."""
        indexing = IndexingOptions()
        if values.get("indexing"):
            raw: dict[str, Any] = json.loads(values["indexing"])  # type: ignore[arg-type]
            features = dict(raw.pop("features"))
            decode = DecodeOptions(**features.pop("decode"))
            indexing = IndexingOptions(**raw, features=FeatureOptions(**features, decode=decode))
        return cls(indexing, WeightingOptions.from_json(values.get("weighting")))

    def with_limits(self, limits: DecodeOptions) -> IndexSettings:
        """These settings with the caller's input limits (`max_pixels`, `min_side`): how an
        image is shrunk and described belongs to the index, what a server accepts does not."""
        decode = replace(
            self.indexing.features.decode, max_pixels=limits.max_pixels, min_side=limits.min_side
        )
        features = replace(self.indexing.features, decode=decode)
        return replace(self, indexing=replace(self.indexing, features=features))


def prepare_entry(
    image_id: str,
    data: bytes,
    tree: VocabularyTree,
    options: IndexingOptions = IndexingOptions(),
    source_path: str | None = None,
    metadata: dict[str, Any] | None = None,
) -> NewImage:
    """Decode, extract and quantise one image. Raises `ImageDecodeError` for bad bytes."""
    features = extract_features(data, options.features)
    return entry_from_features(
        image_id,
        features,
        tree,
        source_path,
        metadata,
        make_thumbnail(data, options.thumbnail_side) if options.thumbnails else None,
    )


def entry_from_features(
    image_id: str,
    features: Features,
    tree: VocabularyTree,
    source_path: str | None = None,
    metadata: dict[str, Any] | None = None,
    thumbnail_jpeg: bytes | None = None,
) -> NewImage:
    words = tree.quantize(features.descriptors)
    return NewImage(
        image_id=image_id,
        width=features.width,
        height=features.height,
        keypoints=features.keypoints,
        words=words,
        source_path=source_path,
        metadata=metadata or {},
        thumbnail_jpeg=thumbnail_jpeg,
        codes=tree.code.encode(features.descriptors) if tree.code is not None else None,
        signatures=tree.signatures(features.descriptors, words),
        geometry=geometry_codes(features.keypoints),
    )
