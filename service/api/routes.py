"""The `/v1` endpoints of the HTTP API.

Endpoints that decode images or touch the index are plain `def` functions: FastAPI runs
them in its threadpool, so feature extraction and scoring never block the event loop.
Image ids may contain `/` (`build` names images by their relative path), hence the
`:path` converters; the thumbnail route is declared first so that `…/thumbnail` reaches it.
"""

from __future__ import annotations

import hashlib
import json
import math
import threading
import uuid
from dataclasses import replace
from datetime import timezone
from typing import Annotated, Any
from urllib.parse import quote

from fastapi import APIRouter, Depends, File, Form, Query, Request, Response, UploadFile

from viewfinder.indexer.decode import ImageDecodeError
from viewfinder.service.api.access import require_reader, require_writer
from viewfinder.service.api.errors import ApiError, ErrorBodyResponses, not_found
from viewfinder.service.api.schemas import AddedImage, ImageInfo, ImagePage, QueryInfo, SearchHit, SearchResponse, Stats
from viewfinder.service.api.settings import Settings
from viewfinder.service.api.uploads import read_upload
from viewfinder.service.search.query import MatchingMode, SearchOptions, VerifyMode
from viewfinder.service.search.region import Roi, RoiError, parse_roi
from viewfinder.service.search.scoring import RankingMode
from viewfinder.service.search.visual_index import NoFeaturesError, VisualIndex
from viewfinder.storage.catalogue import ImageRecord

router = APIRouter(prefix="/v1", responses=ErrorBodyResponses)

#: Longest accepted image id, characters.
MAX_IMAGE_ID_LENGTH = 512

_S = SearchOptions()


def _index(request: Request) -> VisualIndex:
    return request.app.state.index


def _jobs(request: Request) -> threading.BoundedSemaphore:
    """Held while an image is decoded and searched or indexed (CPU-bound work)."""
    return request.app.state.jobs


def _settings(request: Request) -> Settings:
    return request.app.state.settings


def thumbnail_url(image_id: str) -> str:
    return f"/v1/images/{quote(image_id, safe='/')}/thumbnail"


def _image_info(record: ImageRecord) -> ImageInfo:
    added_at = record.added_at
    if added_at.tzinfo is None:  # stored in UTC; SQLite drops the zone
        added_at = added_at.replace(tzinfo=timezone.utc)
    return ImageInfo(image_id=record.image_id, width=record.width, height=record.height,
                     num_features=record.num_features, metadata=record.metadata,
                     added_at=added_at, thumbnail_url=thumbnail_url(record.image_id))


def parse_image_id(value: str | None, default: str) -> str:
    """A client-chosen id, checked; `default` when none was given."""
    if value is None or value == "":
        return default
    if len(value) > MAX_IMAGE_ID_LENGTH or value != value.strip() or value.startswith("/") \
            or any(ord(c) < 32 or ord(c) == 127 for c in value):
        raise ApiError(422, "invalid_request",
                       f"image_id must be 1–{MAX_IMAGE_ID_LENGTH} printable characters, "
                       "without surrounding spaces or a leading '/'")
    return value


def _no_constant(name: str) -> Any:
    raise ApiError(422, "invalid_request", f"metadata is not valid JSON: {name} is not a JSON value")


def _finite(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):  # 1e400: valid JSON, but no float holds it
        raise ApiError(422, "invalid_request", f"metadata: {text} is out of range of a 64-bit float")
    return value


def parse_metadata(value: str | None) -> dict[str, Any]:
    """The `metadata` form field: a JSON object (absent or empty → `{}`). Python's parser
    also takes `NaN` and `Infinity`, which JSON has no token for, and reads `1e400` as
    infinity: they are refused (no database's JSON type, nor any response, could carry them)."""
    if value is None or value.strip() == "":
        return {}
    try:
        parsed = json.loads(value, parse_constant=_no_constant, parse_float=_finite)
    except json.JSONDecodeError as exc:
        raise ApiError(422, "invalid_request", f"metadata is not valid JSON: {exc.msg}") from exc
    if not isinstance(parsed, dict):
        raise ApiError(422, "invalid_request", "metadata must be a JSON object")
    return parsed


def query_region(value: str | None) -> Roi | None:
    """The `roi` parameter (see `parse_roi`), a 422 when it is malformed."""
    try:
        return parse_roi(value)
    except RoiError as exc:
        raise ApiError(422, "invalid_request", f"roi: {exc}") from exc


@router.post("/images", status_code=201, response_model=AddedImage,
             dependencies=[Depends(require_writer)], summary="Add or replace an image")
def add_image(
    request: Request,
    file: Annotated[UploadFile, File(description="The image (JPEG, PNG, WebP, TIFF, BMP, GIF…).")],
    image_id: Annotated[str | None, Form(description="Id to store it under; default: a new id.")] = None,
    metadata: Annotated[str | None, Form(description="A JSON object kept with the image.")] = None,
) -> AddedImage:
    """Index an image. It is searchable, and durable, as soon as the response is sent.
    Adding an id that exists replaces that image."""
    image_id = parse_image_id(image_id, uuid.uuid4().hex)
    meta = parse_metadata(metadata)
    data = read_upload(file, _settings(request).max_upload_bytes)
    if not data:
        raise ImageDecodeError("empty file")
    index = _index(request)
    try:
        with _jobs(request):
            entry = index.prepare_entry(image_id, data, meta)
    except NoFeaturesError as exc:
        raise ApiError(422, "no_features", str(exc)) from exc
    outcome = index.add_entry(entry)
    return AddedImage(image_id=image_id, num_features=outcome.num_features, replaced=outcome.replaced)


@router.get("/images", response_model=ImagePage, dependencies=[Depends(require_reader)],
            summary="List the collection")
def list_images(
    request: Request,
    offset: Annotated[int, Query(ge=0, description="Records to skip.")] = 0,
    limit: Annotated[int, Query(ge=1, description="Records to return (capped by the server).")] = 50,
) -> ImagePage:
    limit = min(limit, _settings(request).max_page_size)
    records, total = _index(request).page(offset, limit)
    return ImagePage(images=[_image_info(r) for r in records], total=total, offset=offset, limit=limit)


@router.get("/images/{image_id:path}/thumbnail", dependencies=[Depends(require_reader)],
            response_class=Response, summary="Thumbnail of an image (JPEG)",
            responses={200: {"content": {"image/jpeg": {}}}})
def get_thumbnail(request: Request, image_id: str) -> Response:
    """A small JPEG preview (the service never keeps the originals)."""
    jpeg = _index(request).thumbnail(image_id)
    if jpeg is None:
        raise not_found(f"thumbnail of image {image_id!r}")
    etag = '"' + hashlib.sha1(jpeg).hexdigest() + '"'
    headers = {"ETag": etag, "Cache-Control": "no-cache"}
    if request.headers.get("if-none-match") == etag:
        return Response(status_code=304, headers=headers)
    return Response(jpeg, media_type="image/jpeg", headers=headers)


@router.get("/images/{image_id:path}", response_model=ImageInfo, dependencies=[Depends(require_reader)],
            summary="One image's record")
def get_image(request: Request, image_id: str) -> ImageInfo:
    record = _index(request).get(image_id)
    if record is None:
        raise not_found(f"image {image_id!r}")
    return _image_info(record)


@router.delete("/images/{image_id:path}", status_code=204, response_class=Response,
               dependencies=[Depends(require_writer)], summary="Delete an image")
def delete_image(request: Request, image_id: str) -> Response:
    """Remove an image; it never appears in a result again."""
    if not _index(request).delete(image_id):
        raise not_found(f"image {image_id!r}")
    return Response(status_code=204)


@router.post("/search", response_model=SearchResponse, dependencies=[Depends(require_reader)],
             summary="Search with a photo")
def search(
    request: Request,
    file: Annotated[UploadFile, File(description="The query photo.")],
    top_k: Annotated[int, Query(ge=1, description="Hits returned (capped by the server).")] = _S.top_k,
    verify: Annotated[VerifyMode, Query(description="Spatial verification of the shortlist.")] = _S.verify,
    roi: Annotated[str | None, Query(description="Region of the query to search with: x0,y0,x1,y1 "
                                                 "(query pixels).", examples=["0,0,640,480"])] = None,
    min_inliers: Annotated[int, Query(ge=4, description="Inliers a verified hit needs.")] = _S.min_inliers,
    matching: Annotated[MatchingMode,
                        Query(description="How tentative matches are formed: nearest-neighbour "
                                          "descriptor codes (when the index keeps them) or shared "
                                          "visual words.")] = _S.matching,
    ranking: Annotated[RankingMode,
                       Query(description="Bag-of-words ranking: Hamming embedding (when the index's postings "
                                         "carry signatures) or plain tf-idf.")] = _S.scoring.ranking,
) -> SearchResponse:
    """Find the collection images that show what the photo shows, ranked by verified score.
    `transform` maps database-image pixels into the query; `polygon` is the database
    image's outline in query pixels (both null without verification)."""
    settings = _settings(request)
    if top_k > settings.max_top_k:
        raise ApiError(422, "invalid_request", f"top_k must be at most {settings.max_top_k}")
    region = query_region(roi)
    data = read_upload(file, settings.max_upload_bytes)
    if not data:
        raise ImageDecodeError("empty file")
    options = SearchOptions(top_k=top_k, verify=verify, matching=matching, shortlist=max(settings.shortlist, top_k),
                            scoring=_S.scoring.with_ranking(ranking),
                            verification=replace(_S.verification, min_inliers=min_inliers))
    with _jobs(request):
        result = _index(request).search(data, options, region)
    hits = [SearchHit(image_id=h.image_id, score=h.score, bow_score=h.bow_score, num_inliers=h.num_inliers,
                      transform=h.query_from_db.tolist() if h.query_from_db is not None else None,
                      polygon=h.polygon.tolist() if h.polygon is not None else None,
                      metadata=h.metadata, width=h.width, height=h.height,
                      thumbnail_url=thumbnail_url(h.image_id))
            for h in result.hits]
    return SearchResponse(results=hits, timing_ms={k: round(v, 3) for k, v in result.timing_ms.items()},
                          query=QueryInfo(width=result.query_width, height=result.query_height,
                                          num_features=result.num_query_features))


@router.get("/stats", response_model=Stats, dependencies=[Depends(require_reader)], summary="Index statistics")
def stats(request: Request) -> Stats:
    return Stats(**_index(request).stats())
