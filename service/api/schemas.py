"""The JSON bodies of the HTTP API (pydantic models).

These describe what clients send and receive; they are built from the engine's records
(`ImageRecord`, `Hit`) and are never the database tables. Coordinates are `(x, y)`
pixels as in OpenCV, origin at the top-left corner.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from datetime import datetime
from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import BaseModel, Field, TypeAdapter
from pydantic_core import PydanticSerializationError

from viewfinder.service.search.verification import MAX_INLIER_PAIRS

if TYPE_CHECKING:
    from viewfinder.service.search.query import SearchResult

#: Bounds of the integer parameters (422 past them). The largest offset is the largest SQL
#: integer; `limit` and `top_k` are also capped by the server's settings.
MAX_OFFSET = 2**63 - 1
#: Largest `limit` accepted (the page returned holds at most `max_page_size` records).
MAX_LIMIT = 1_000_000
#: Largest `top_k` any server accepts (`max_top_k`, 100 by default, is the actual cap).
MAX_TOP_K = 10_000
#: Largest `min_inliers` (more than any image has features: nothing would be verified).
MAX_MIN_INLIERS = 100_000


class ErrorDetail(BaseModel):
    code: str = Field(description="Machine-readable error code, e.g. `invalid_image`.")
    message: str = Field(description="Human-readable explanation.")


class ErrorBody(BaseModel):
    """The body of every 4xx and 5xx response."""

    error: ErrorDetail


class AddedImage(BaseModel):
    """Answer to `POST /v1/images`."""

    image_id: str
    num_features: int = Field(description="Local features indexed.")
    replaced: bool = Field(description="True when an image of the same id was replaced.")


class MetadataUpdate(BaseModel):
    """Body of `PATCH /v1/images/{image_id}`."""

    metadata: dict[str, Any] = Field(
        description="The image's new metadata, replacing the old (a JSON object, "
        "with the limits of an add's)."
    )


class ImageInfo(BaseModel):
    """One image of the collection."""

    image_id: str
    width: int = Field(description="Width of the original image, px.")
    height: int = Field(description="Height of the original image, px.")
    num_features: int
    metadata: dict[str, Any]
    added_at: datetime
    thumbnail_url: str


class ImagePage(BaseModel):
    """A page of `GET /v1/images`, in the order images were added."""

    images: list[ImageInfo]
    total: int = Field(description="Images in the collection.")
    offset: int
    limit: int


#: One inlier match: `[query_x, query_y, db_x, db_y]`, px.
Match = Annotated[list[float], Field(min_length=4, max_length=4)]


class SearchHit(BaseModel):
    """One result of a search, best first."""

    image_id: str
    score: float = Field(
        description="Ranking score: inliers + bow_score when verified (`min_inliers` + its "
        "edge score, the share of its edge points on the query's edges, for a hit verified "
        "by its edges alone), else bow_score."
    )
    bow_score: float = Field(description="Bag-of-words (tf-idf) similarity.")
    num_inliers: int = Field(description="Matches consistent with `transform`; 0 when unverified.")
    verified: bool = Field(
        description="Spatial verification confirmed the hit (at least `min_inliers` keypoint "
        "inliers, or edges that confirm its pose: see `verified_by`); false for the "
        "bag-of-words padding and with `verify=none`."
    )
    verified_by: Literal["keypoints", "edges", "both"] | None = Field(
        None,
        description="What verified the hit: its keypoint inliers, its edges (chamfer "
        "verification of a pose from a few matches, `chamfer=rescue`), or both (a hit with "
        "few inliers whose edges confirmed it, `chamfer=confirm`); null when unverified.",
    )
    transform: list[list[float]] | None = Field(
        description="3×3 homography mapping database-image pixels (x, y, 1) into query pixels; "
        "null when the hit was not verified."
    )
    polygon: list[list[float]] | None = Field(
        description="The database image's outline (4 corners, (x, y)) in query pixels; "
        "null when unverified."
    )
    metadata: dict[str, Any]
    width: int = Field(description="Width of the database image, px.")
    height: int = Field(description="Height of the database image, px.")
    thumbnail_url: str
    matches: list[Match] | None = Field(
        None,
        description="With `return_matches=true`, a verified hit's inlier matches, "
        "`[query_x, query_y, db_x, db_y]`: the query point in query pixels (EXIF orientation "
        "applied, as `polygon`), the database point in the database image's pixels (as "
        f"`width`, `height` and `transform`'s input); at most {MAX_INLIER_PAIRS}, an evenly "
        "spread subset when there are more inliers. Null otherwise.",
        max_length=MAX_INLIER_PAIRS,
    )


class QueryInfo(BaseModel):
    width: int = Field(
        description="Width of the query image as seen (EXIF orientation applied), px."
    )
    height: int = Field(description="Height of the query image, px.")
    num_features: int = Field(
        description="Local features used (inside the roi when one was given)."
    )


class SearchResponse(BaseModel):
    """Answer to `POST /v1/search`."""

    results: list[SearchHit]
    timing_ms: dict[str, float] = Field(description="Time spent per stage, ms.")
    query: QueryInfo
    partial: bool = Field(
        False,
        description="True when some shard of a sharded index did not answer in time: the "
        "results are the other shards' (named in missing_shards).",
    )
    missing_shards: list[str] = Field(
        default_factory=list, description="The shards that did not answer (when partial)."
    )


def search_response(result: SearchResult, thumbnail_url: Callable[[str], str]) -> SearchResponse:
    """The response to a search that gave `result`; `thumbnail_url(image_id)` is each hit's
    thumbnail link."""
    hits = [
        SearchHit(
            image_id=h.image_id,
            score=h.score,
            bow_score=h.bow_score,
            num_inliers=h.num_inliers,
            verified=h.verified,
            verified_by=h.verified_by,
            transform=h.query_from_db.tolist() if h.query_from_db is not None else None,
            polygon=h.polygon.tolist() if h.polygon is not None else None,
            metadata=h.metadata,
            width=h.width,
            height=h.height,
            thumbnail_url=thumbnail_url(h.image_id),
            matches=h.matches.tolist() if h.matches is not None else None,
        )
        for h in result.hits
    ]
    return SearchResponse(
        partial=bool(result.missing_shards),
        missing_shards=list(result.missing_shards),
        results=hits,
        timing_ms={k: round(v, 3) for k, v in result.timing_ms.items()},
        query=QueryInfo(
            width=result.query_width,
            height=result.query_height,
            num_features=result.num_query_features,
        ),
    )


class Stats(BaseModel):
    images: int
    features: int
    vocabulary_size: int = Field(description="Visual words of the vocabulary tree.")
    index_bytes: int | None = Field(
        description="Bytes on disk (SQLite); null for database servers."
    )
    generation: int = Field(description="Counter that changes with every committed write.")
    prepared_generation: int | None = Field(
        description="Write generation of the last `prepare` (which froze the weighting); "
        "null before the first."
    )
    added_since_prepare: int = Field(
        description="Images added (replacements included) since the last prepare."
    )
    deleted_since_prepare: int = Field(
        description="Images deleted (replaced ones included) since the last prepare."
    )
    segments: int = Field(description="Posting segments; `prepare` merges them into one.")


class Health(BaseModel):
    status: str


_METADATA = TypeAdapter(ImageInfo.model_fields["metadata"].annotation)


def metadata_serialisation_problem(metadata: dict[str, Any]) -> str | None:
    """Why the response serialiser (pydantic's, as `ImageInfo` and `SearchHit` write
    `metadata`) would not give `metadata` back unchanged, or None when it does."""
    try:
        text = _METADATA.dump_json(metadata)
    except (PydanticSerializationError, ValueError, RecursionError) as exc:
        return f"metadata cannot be written as JSON: {exc}"
    if json.loads(text) != metadata:
        return "metadata does not read back unchanged from its JSON"
    return None
