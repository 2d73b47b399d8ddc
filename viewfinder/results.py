"""The answer to a search as the Python API gives it: `SearchResult` and its `Hit`s.

They carry the names of the HTTP API's search response (`SearchHit` in
`viewfinder.service.api.schemas`): `image_id`, `score`, `bow_score`, `num_inliers`,
`verified`, `verified_by`, `transform`, `polygon`, `metadata`, `width`, `height`,
`matches`. Coordinates are `(x, y)` pixels as in OpenCV, origin at the top-left corner;
`transform` maps database-image pixels into the query's, `polygon` is the database image's
outline in query pixels.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, fields
from typing import Any, overload

import numpy as np

from viewfinder.service.search import query as engine

#: The keys of a hit's record (`Hit.to_record`), in the HTTP response's order.
RECORD_KEYS = (
    "image_id",
    "score",
    "bow_score",
    "num_inliers",
    "verified",
    "verified_by",
    "transform",
    "polygon",
    "metadata",
    "width",
    "height",
    "matches",
)


def _shape(array: np.ndarray | None) -> str:
    return "None" if array is None else "<" + "×".join(map(str, array.shape)) + " array>"


@dataclass(frozen=True, repr=False)
class Hit:
    """One image of the collection that a search found, best first in its result."""

    image_id: str
    # Ranking score: num_inliers + bow_score when verified (min_inliers + its edge score for
    # a hit verified by its edges alone), else bow_score.
    score: float
    bow_score: float  # the bag-of-words (tf-idf or Hamming embedding) similarity
    num_inliers: int  # matches consistent with `transform`; 0 when unverified
    # Spatial verification confirmed it: at least `min_inliers` keypoint inliers, or edges
    # that confirm its pose (`verified_by`).
    verified: bool
    verified_by: str | None  # "keypoints", "edges" or "both"; None when unverified
    transform: np.ndarray | None  # (3, 3) float64 homography, database px → query px
    polygon: np.ndarray | None  # (4, 2) float64 outline of the database image in query px
    metadata: dict[str, Any]  # the image's metadata, as it was added
    width: int  # of the database image, px
    height: int  # of the database image, px
    # With `matches=True`, a verified hit's inlier pairs `(M, 4) float64`, rows
    # `[query_x, query_y, db_x, db_y]` (at most 500); else None.
    matches: np.ndarray | None = None

    @classmethod
    def of(cls, hit: engine.Hit) -> Hit:
        """The engine's hit (`query_from_db` is `transform`) with plain Python values."""
        return cls(
            image_id=hit.image_id,
            score=float(hit.score),
            bow_score=float(hit.bow_score),
            num_inliers=int(hit.num_inliers),
            verified=bool(hit.verified),
            verified_by=hit.verified_by,
            transform=hit.query_from_db,
            polygon=hit.polygon,
            metadata=dict(hit.metadata),
            width=int(hit.width),
            height=int(hit.height),
            matches=hit.matches,
        )

    def to_record(self) -> dict[str, Any]:
        """The hit as a dict of `RECORD_KEYS`: plain Python values, and the arrays as they
        are (`transform` and `polygon`, or None)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def __repr__(self) -> str:
        return (
            f"Hit(image_id={self.image_id!r}, score={self.score:.4f}, "
            f"bow_score={self.bow_score:.4f}, num_inliers={self.num_inliers}, "
            f"verified={self.verified}, verified_by={self.verified_by!r}, "
            f"transform={_shape(self.transform)}, "
            f"polygon={_shape(self.polygon)}, metadata={self.metadata!r}, "
            f"width={self.width}, height={self.height})"
        )


@dataclass(frozen=True, repr=False)
class SearchResult:
    """The hits of one search, best first, and what the search cost. Iterating, indexing
    and `len` apply to `hits`."""

    hits: tuple[Hit, ...]
    timing_ms: dict[str, float]  # by stage (`decode_extract` or `load`, …, `total`), ms
    num_query_features: int  # local features of the query (inside the roi, if any)
    query_width: int  # px, EXIF orientation applied
    query_height: int  # px
    # The shards of a sharded index that did not answer: the hits are the others'.
    missing_shards: tuple[str, ...] = ()

    @classmethod
    def of(cls, result: engine.SearchResult) -> SearchResult:
        return cls(
            hits=tuple(Hit.of(h) for h in result.hits),
            timing_ms={stage: float(ms) for stage, ms in result.timing_ms.items()},
            num_query_features=int(result.num_query_features),
            query_width=int(result.query_width),
            query_height=int(result.query_height),
            missing_shards=tuple(result.missing_shards),
        )

    @property
    def partial(self) -> bool:
        """Whether some shard did not answer (`missing_shards`)."""
        return bool(self.missing_shards)

    def to_records(self) -> list[dict[str, Any]]:
        """One dict per hit (`Hit.to_record`), best first: what `pandas.DataFrame` takes."""
        return [hit.to_record() for hit in self.hits]

    def __iter__(self) -> Iterator[Hit]:
        return iter(self.hits)

    def __len__(self) -> int:
        return len(self.hits)

    @overload
    def __getitem__(self, index: int) -> Hit: ...
    @overload
    def __getitem__(self, index: slice) -> tuple[Hit, ...]: ...
    def __getitem__(self, index: int | slice) -> Hit | tuple[Hit, ...]:
        return self.hits[index]

    def __repr__(self) -> str:
        num_verified = sum(hit.verified for hit in self.hits)
        head = (
            f"SearchResult: {len(self.hits)} hits ({num_verified} verified), "
            f"{self.num_query_features} query features, "
            f"{self.timing_ms.get('total', 0.0):.1f} ms"
        )
        if self.missing_shards:
            head += f", missing shards: {', '.join(self.missing_shards)}"
        if not self.hits:
            return head
        width = max(len("image_id"), *(len(hit.image_id) for hit in self.hits))
        lines = [head, f"rank  {'image_id':<{width}}  {'score':>10}  inliers  verified"]
        lines += [
            f"{rank:>4}  {hit.image_id:<{width}}  {hit.score:>10.4f}  {hit.num_inliers:>7}  "
            f"{'✓' if hit.verified else ''}".rstrip()
            for rank, hit in enumerate(self.hits, start=1)
        ]
        return "\n".join(lines)
