"""The JSON bodies of the HTTP API (pydantic models).

These describe what clients send and receive; they are built from the engine's records
(`ImageRecord`, `Hit`) and are never the database tables. Coordinates are `(x, y)`
pixels as in OpenCV, origin at the top-left corner.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import BaseModel, Field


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


class SearchHit(BaseModel):
    """One result of a search, best first."""

    image_id: str
    score: float = Field(description="Ranking score: inliers + bow_score when verified, else bow_score.")
    bow_score: float = Field(description="Bag-of-words (tf-idf) similarity.")
    num_inliers: int = Field(description="Matches consistent with `transform`; 0 when unverified.")
    transform: list[list[float]] | None = Field(
        description="3×3 homography mapping database-image pixels (x, y, 1) into query pixels; "
                    "null when the hit was not verified.")
    polygon: list[list[float]] | None = Field(
        description="The database image's outline (4 corners, (x, y)) in query pixels; null when unverified.")
    metadata: dict[str, Any]
    width: int = Field(description="Width of the database image, px.")
    height: int = Field(description="Height of the database image, px.")
    thumbnail_url: str


class QueryInfo(BaseModel):
    width: int = Field(description="Width of the query image as seen (EXIF orientation applied), px.")
    height: int = Field(description="Height of the query image, px.")
    num_features: int = Field(description="Local features used (inside the roi when one was given).")


class SearchResponse(BaseModel):
    """Answer to `POST /v1/search`."""

    results: list[SearchHit]
    timing_ms: dict[str, float] = Field(description="Time spent per stage, ms.")
    query: QueryInfo


class Stats(BaseModel):
    images: int
    features: int
    vocabulary_size: int = Field(description="Visual words of the vocabulary tree.")
    index_bytes: int | None = Field(description="Bytes on disk (SQLite); null for database servers.")
    generation: int = Field(description="Counter that changes with every committed write.")
    prepared_generation: int | None = Field(
        description="Write generation of the last `prepare` (which froze the weighting); null before the first.")
    added_since_prepare: int = Field(description="Images added (replacements included) since the last prepare.")
    deleted_since_prepare: int = Field(description="Images deleted (replaced ones included) since the last prepare.")
    segments: int = Field(description="Posting segments; `prepare` merges them into one.")


class Health(BaseModel):
    status: str
