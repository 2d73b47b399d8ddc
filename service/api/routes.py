"""The `/v1` endpoints of the HTTP API.

Endpoints that decode images or touch the index are plain `def` functions: FastAPI runs
them in its threadpool, so feature extraction and scoring never block the event loop.
Image ids may contain `/` (`build` names images by their relative path), hence the
`:path` converters; the thumbnail route is declared first so that `…/thumbnail` reaches it.
Every id a route takes follows the grammar of `catalogue.image_id_problem` (422 otherwise),
which keeps every stored id addressable; every integer parameter is bounded (422 past it).
The two image uploads take the image as a multipart `file` or as the raw body
(`uploads.receive_image`); their request bodies are documented by `image_request_body`.
"""

from __future__ import annotations

import hashlib
import threading
import uuid
from datetime import timezone
from typing import Annotated, Any
from urllib.parse import quote

from fastapi import APIRouter, Body, Depends, Query, Request, Response

from viewfinder.indexer.decode import ImageDecodeError
from viewfinder.service.api.access import require_reader, require_writer
from viewfinder.service.api.errors import (
    ApiError,
    ErrorBodyResponses,
    MultipartErrorResponses,
    WriteErrorResponses,
    not_found,
)
from viewfinder.service.api.schemas import (
    MAX_LIMIT,
    MAX_OFFSET,
    AddedImage,
    ErrorBody,
    ImageInfo,
    ImagePage,
    MetadataUpdate,
    SearchResponse,
    Stats,
    metadata_serialisation_problem,
    search_response,
)
from viewfinder.service.api.search_params import SearchParams
from viewfinder.service.api.settings import Settings
from viewfinder.service.api.uploads import ReceivedImage, media_type, receive_image
from viewfinder.service.search.index_front import NoFeaturesError
from viewfinder.service.search.index_location import AnyIndex
from viewfinder.service.search.metadata_filter import (
    MAX_FILTER_TERMS,
    FilterError,
    MetadataFilter,
    parse_filter,
)
from viewfinder.service.search.query import SearchOptions
from viewfinder.service.search.region import Roi, RoiError, parse_roi
from viewfinder.storage.catalogue import (
    ImageRecord,
    MetadataError,
    image_id_problem,
    metadata_from_json,
    metadata_problem,
)

router = APIRouter(prefix="/v1", responses=ErrorBodyResponses)

_S = SearchOptions()


def _index(request: Request) -> AnyIndex:
    """The open index; `IndexNotReadyError` (a 503) while it cannot be searched yet."""
    return request.app.state.gate.index()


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
    return ImageInfo(
        image_id=record.image_id,
        width=record.width,
        height=record.height,
        num_features=record.num_features,
        metadata=record.metadata,
        added_at=added_at,
        thumbnail_url=thumbnail_url(record.image_id),
    )


def checked_id(image_id: str) -> str:
    """An id from a URL or a form, or a 422 `ApiError` saying why it cannot name an image."""
    problem = image_id_problem(image_id)
    if problem:
        raise ApiError(422, "invalid_request", f"image_id: {problem}")
    return image_id


def thumbnail_owner(image_id: str) -> str | None:
    """The id whose thumbnail URL `image_id` spells (`X/thumbnail` with X an id), or None:
    such a URL names the thumbnail, which takes only GET (405 for any other method)."""
    owner, slash, last = image_id.rpartition("/")
    return owner if slash and last == "thumbnail" and image_id_problem(owner) is None else None


def parse_image_id(value: str | None, default: str) -> str:
    """A client-chosen id, checked; `default` when none was given."""
    if value is None or value == "":
        return default
    return checked_id(value)


def parse_metadata(value: str | None) -> dict[str, Any]:
    """The `metadata` form field: a JSON object (absent or empty → `{}`) within the limits
    of `catalogue.metadata_from_json`, which the response serialiser also writes back
    unchanged; a 422 `ApiError` saying why otherwise."""
    if value is None or value.strip() == "":
        return {}
    try:
        metadata = metadata_from_json(value)
    except MetadataError as exc:
        raise ApiError(422, "invalid_request", str(exc)) from exc
    problem = metadata_serialisation_problem(metadata)
    if problem:
        raise ApiError(422, "invalid_request", problem)
    return metadata


def query_region(value: str | None) -> Roi | None:
    """The `roi` parameter (see `parse_roi`), a 422 when it is malformed."""
    try:
        return parse_roi(value)
    except RoiError as exc:
        raise ApiError(422, "invalid_request", f"roi: {exc}") from exc


def image_request_body(fields: dict[str, dict[str, Any]], required: bool = True) -> dict[str, Any]:
    """The OpenAPI `requestBody` of an upload: a multipart form with `file` and `fields`
    (text), or the image itself as the body."""
    binary = {"type": "string", "format": "binary"}
    form = {
        "type": "object",
        "required": ["file"],
        "properties": {
            "file": {**binary, "description": "The image (JPEG, PNG, WebP, TIFF, BMP, GIF…)."},
            **fields,
        },
    }
    raw = {"schema": binary}
    return {
        "requestBody": {
            "required": required,
            "content": {
                "multipart/form-data": {"schema": form},
                "image/*": raw,
                "application/octet-stream": raw,
            },
            "description": "The image as the `file` field of a form, or as the whole body "
            "(`Content-Type: image/…` or `application/octet-stream`); any other Content-Type "
            "is refused with 415.",
        }
    }


#: Characters of `metadata` as a query parameter: a URL must stay within what HTTP servers
#: read as a request line (uvicorn's h11: 16 KiB with the headers, percent-encoded).
MAX_QUERY_METADATA_LENGTH = 2048

#: The errors of an endpoint that reads an image body.
UploadErrorResponses = {
    **MultipartErrorResponses,
    415: {"model": ErrorBody, "description": "The body is neither a form nor an image"},
}


def _max_upload(request: Request) -> int:
    return _settings(request).max_upload_bytes


async def added_image(request: Request) -> ReceivedImage:
    """The image of an add, with its form fields."""
    return await receive_image(request, _max_upload(request), ("image_id", "metadata"))


@router.post(
    "/images",
    status_code=201,
    response_model=AddedImage,
    dependencies=[Depends(require_writer)],
    summary="Add or replace an image",
    responses={
        **UploadErrorResponses,
        **WriteErrorResponses,
        200: {"model": AddedImage, "description": "An image of that id was replaced"},
    },
    openapi_extra=image_request_body(
        {
            "image_id": {
                "type": "string",
                "description": "Id to store it under; default: a new id.",
            },
            "metadata": {"type": "string", "description": "A JSON object kept with the image."},
        }
    ),
)
def add_image(
    request: Request,
    response: Response,
    upload: Annotated[ReceivedImage, Depends(added_image)],
    image_id: Annotated[
        str | None,
        Query(
            description="With a raw body: the id to store it under; default: a "
            "new id. (A form sends it as a field.)"
        ),
    ] = None,
    metadata: Annotated[
        str | None,
        Query(
            max_length=MAX_QUERY_METADATA_LENGTH,
            description="With a raw body: a JSON object kept with the image "
            f"(at most {MAX_QUERY_METADATA_LENGTH} characters in a "
            "URL; a form, or a PATCH, takes more). (A form sends it "
            "as a field.)",
        ),
    ] = None,
) -> AddedImage:
    """Index an image. It is searchable, and durable, as soon as the response is sent.
    Adding an id that exists replaces that image (200 then, 201 for a new one). The image
    comes as the form field `file`, or as the whole body with `Content-Type: image/…` or
    `application/octet-stream` (then `image_id` and `metadata` are query parameters)."""
    if not upload.raw and (image_id is not None or metadata is not None):
        raise ApiError(
            422,
            "invalid_request",
            "image_id and metadata are form fields when the image is a form's "
            "`file` (query parameters go with a raw image body)",
        )
    if (
        upload.raw
    ):  # a query parameter, when given, is an id (no empty form field to stand for "none")
        image_id = checked_id(image_id) if image_id is not None else uuid.uuid4().hex
    else:
        image_id = parse_image_id(upload.fields.get("image_id"), uuid.uuid4().hex)
        metadata = upload.fields.get("metadata")
    meta = parse_metadata(metadata)
    if not upload.data:
        raise ImageDecodeError("empty file")
    index = _index(request)
    try:
        with _jobs(request):
            entry = index.prepare_entry(image_id, upload.data, meta)
    except NoFeaturesError as exc:
        raise ApiError(422, "no_features", str(exc)) from exc
    outcome = index.add_entry(entry)
    if outcome.replaced:
        response.status_code = 200
    return AddedImage(
        image_id=image_id, num_features=outcome.num_features, replaced=outcome.replaced
    )


@router.get(
    "/images",
    response_model=ImagePage,
    dependencies=[Depends(require_reader)],
    summary="List the collection",
)
def list_images(
    request: Request,
    offset: Annotated[int, Query(ge=0, le=MAX_OFFSET, description="Records to skip.")] = 0,
    limit: Annotated[
        int,
        Query(
            ge=1,
            le=MAX_LIMIT,
            description="Records to return (capped by the server's `max_page_size`).",
        ),
    ] = 50,
) -> ImagePage:
    limit = min(limit, _settings(request).max_page_size)
    records, total = _index(request).page(offset, limit)
    return ImagePage(
        images=[_image_info(r) for r in records], total=total, offset=offset, limit=limit
    )


@router.get(
    "/images/{image_id:path}/thumbnail",
    dependencies=[Depends(require_reader)],
    response_class=Response,
    summary="Thumbnail of an image (JPEG)",
    responses={200: {"content": {"image/jpeg": {}}}},
)
def get_thumbnail(request: Request, image_id: str) -> Response:
    """A small JPEG preview (the service never keeps the originals)."""
    jpeg = _index(request).thumbnail(checked_id(image_id))
    if jpeg is None:
        raise not_found(f"thumbnail of image {image_id!r}")
    etag = '"' + hashlib.sha1(jpeg).hexdigest() + '"'
    headers = {"ETag": etag, "Cache-Control": "no-cache"}
    if request.headers.get("if-none-match") == etag:
        return Response(status_code=304, headers=headers)
    return Response(jpeg, media_type="image/jpeg", headers=headers)


@router.get(
    "/images/{image_id:path}",
    response_model=ImageInfo,
    dependencies=[Depends(require_reader)],
    summary="One image's record",
)
def get_image(request: Request, image_id: str) -> ImageInfo:
    record = _index(request).get(checked_id(image_id))
    if record is None:
        raise not_found(f"image {image_id!r}")
    return _image_info(record)


def not_a_thumbnail(request: Request, image_id: str) -> None:
    """A 405 for a write to a thumbnail's URL (`thumbnail_owner`), before any body is read."""
    if thumbnail_owner(image_id) is not None:
        raise ApiError(
            405,
            "method_not_allowed",
            f"{request.method} is not allowed on a thumbnail; allowed: GET",
            headers={"Allow": "GET"},
        )


@router.patch(
    "/images/{image_id:path}",
    response_model=ImageInfo,
    dependencies=[Depends(require_writer), Depends(not_a_thumbnail)],
    summary="Replace an image's metadata",
    responses={
        **WriteErrorResponses,
        400: {"model": ErrorBody, "description": "The body cannot be read as JSON"},
    },
)
def update_image(
    request: Request, image_id: str, update: Annotated[MetadataUpdate, Body()]
) -> ImageInfo:
    """Replace the metadata of an image (the image itself stays as it is), with the rules
    of an add's metadata; answers the updated record."""
    image_id = checked_id(image_id)
    problem = metadata_problem(update.metadata) or metadata_serialisation_problem(update.metadata)
    if problem:
        raise ApiError(422, "invalid_request", f"metadata: {problem}")
    record = _index(request).update_metadata(image_id, update.metadata)
    if record is None:
        raise not_found(f"image {image_id!r}")
    return _image_info(record)


@router.delete(
    "/images/{image_id:path}",
    status_code=204,
    response_class=Response,
    dependencies=[Depends(require_writer), Depends(not_a_thumbnail)],
    summary="Delete an image",
    responses=WriteErrorResponses,
)
def delete_image(request: Request, image_id: str) -> Response:
    """Remove an image; it never appears in a result again."""
    if not _index(request).delete(checked_id(image_id)):
        raise not_found(f"image {image_id!r}")
    return Response(status_code=204)


def parse_filters(values: list[str] | None) -> MetadataFilter:
    """The `filter` parameters (see `metadata_filter`), a 422 when one is malformed."""
    try:
        return parse_filter(values or [])
    except FilterError as exc:
        raise ApiError(422, "invalid_request", f"filter: {exc}") from exc


async def search_image(request: Request) -> ReceivedImage | None:
    """The query photo; None when the request names an indexed image instead and sends
    no body."""
    if "image_id" in request.query_params and media_type(request) == "":
        return None
    return await receive_image(request, _max_upload(request))


@router.post(
    "/search",
    response_model=SearchResponse,
    dependencies=[Depends(require_reader)],
    summary="Search with a photo, or with an indexed image",
    responses={**UploadErrorResponses},
    openapi_extra=image_request_body({}, required=False),
)
def search(
    request: Request,
    upload: Annotated[ReceivedImage | None, Depends(search_image)],
    params: Annotated[SearchParams, Query()],
    roi: Annotated[
        str | None,
        Query(
            description="Region of the query to search with: x0,y0,x1,y1 "
            "(query pixels; not with `image_id`).",
            examples=["0,0,640,480"],
        ),
    ] = None,
    image_id: Annotated[
        str | None,
        Query(
            description="Search with this indexed image instead of a photo (send "
            "no body): its stored words, signatures, keypoints and "
            "descriptor codes. 404 when it is not indexed."
        ),
    ] = None,
    exclude_self: Annotated[
        bool, Query(description="With `image_id`: leave the image itself out of the results.")
    ] = True,
    filters: Annotated[
        list[str] | None,
        Query(
            alias="filter",
            max_length=MAX_FILTER_TERMS,
            description="`key:value`, repeatable: only images whose metadata "
            "has every such top-level key with that value "
            "(the JSON scalar as text: `3`, `true`, `null`, a "
            "string as it is) are shortlisted and verified.",
            examples=[["city:Paris"]],
        ),
    ] = None,
) -> SearchResponse:
    """Find the collection images that show what the photo shows, ranked by verified score.
    `transform` maps database-image pixels into the query; `polygon` is the database
    image's outline in query pixels (both null without verification). The photo comes as
    the form field `file`, or as the whole body (`Content-Type: image/…` or
    `application/octet-stream`); or, with `image_id` and no body, the query is an image of
    the collection."""
    settings = _settings(request)
    if params.top_k > settings.max_top_k:
        raise ApiError(422, "invalid_request", f"top_k must be at most {settings.max_top_k}")
    region = query_region(roi)
    options = params.options(
        shortlist=max(settings.shortlist, params.top_k),
        metadata_filter=parse_filters(filters),
        fallback=settings.fallback,
    )
    if image_id is not None:
        if upload is not None:
            raise ApiError(422, "invalid_request", "give either an image or image_id, not both")
        if region is not None:
            raise ApiError(
                422, "invalid_request", "roi applies to an uploaded photo, not to image_id"
            )
        image_id = checked_id(image_id)
        with _jobs(request):
            found = _index(request).search_indexed(image_id, options, exclude_self)
        if found is None:
            raise not_found(f"image {image_id!r}")
        return search_response(found, thumbnail_url)
    if upload is None or not upload.data:
        raise ImageDecodeError("empty file")
    with _jobs(request):
        result = _index(request).search(upload.data, options, region)
    return search_response(result, thumbnail_url)


@router.get(
    "/stats",
    response_model=Stats,
    dependencies=[Depends(require_reader)],
    summary="Index statistics",
)
def stats(request: Request) -> Stats:
    return Stats(**_index(request).stats())
