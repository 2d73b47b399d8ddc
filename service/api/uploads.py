"""Receiving uploaded images within a byte limit.

An image comes either as the `file` part of a `multipart/form-data` form, or as the whole
body with `Content-Type: image/…` or `application/octet-stream` (`receive_image`). A body
that is neither a form nor an image is refused with 415.

Two guards: `UploadLimitMiddleware` refuses a request body larger than the limit while it
arrives (from `Content-Length` when the client sends one, otherwise by counting the bytes
received), so an oversized upload is never buffered whole; the image itself (the `file`
part, or a raw body as it streams in) is then checked against its exact limit. Both answer
413. A form that gives one field twice (two `file` parts: which one was meant?) is refused
with 422.
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Sequence
from dataclasses import dataclass, field

from fastapi import HTTPException, Request
from starlette.datastructures import FormData
from starlette.datastructures import UploadFile as StarletteUploadFile
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from viewfinder.service.api.errors import ApiError, error_response

#: Room allowed in a multipart body beyond the file itself (boundaries, small form fields), bytes.
MULTIPART_OVERHEAD = 64 * 1024

_CHUNK = 1024 * 1024


def too_large_message(limit: int) -> str:
    return f"upload exceeds the limit of {limit} bytes"


class UploadLimitMiddleware:
    """ASGI middleware refusing request bodies over `max_body_bytes` with 413."""

    def __init__(self, app: ASGIApp, max_body_bytes: int, file_limit: int) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes
        self.file_limit = file_limit  # the limit named in the error message, bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] not in ("POST", "PUT", "PATCH"):
            await self.app(scope, receive, send)
            return
        declared = dict(scope["headers"]).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_body_bytes:
            response = error_response(
                413,
                "upload_too_large",
                too_large_message(self.file_limit),
                headers={"Connection": "close"},
            )
            await response(scope, receive, send)
            return
        received = 0

        async def limited_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_body_bytes:
                    # FastAPI re-raises an HTTPException met while reading the body.
                    raise HTTPException(
                        413,
                        {"code": "upload_too_large", "message": too_large_message(self.file_limit)},
                    )
            return message

        await self.app(scope, limited_receive, send)


#: Media types read as a form (no `Content-Type` reads as an empty form).
FORM_TYPES = ("multipart/form-data", "application/x-www-form-urlencoded", "")
#: What the 422 for a missing image says.
MISSING_FILE = (
    "file: Field required (send the image as the multipart/form-data field `file`, or as the whole "
    "body with Content-Type image/… or application/octet-stream)"
)


@dataclass(frozen=True)
class ReceivedImage:
    """An uploaded image: its bytes, the form's text `fields` (a form only) and whether
    it came as a raw body."""

    data: bytes
    raw: bool
    fields: dict[str, str] = field(default_factory=dict)


def media_type(request: Request) -> str:
    """The request's media type, lower-case, without parameters ('' when none is given)."""
    return request.headers.get("content-type", "").split(";", 1)[0].strip().lower()


def is_raw_image(kind: str) -> bool:
    return kind == "application/octet-stream" or (
        kind.startswith("image/") and len(kind) > len("image/")
    )


async def read_raw_body(request: Request, max_bytes: int) -> bytes:
    """The request body as it streams in, or a 413 `ApiError` as soon as it passes
    `max_bytes` (nothing past the limit is kept)."""
    return await _bounded(request.stream(), max_bytes)


async def _bounded(chunks: AsyncIterator[bytes], max_bytes: int) -> bytes:
    """The bytes of `chunks` joined, or a 413 `ApiError` as soon as they pass `max_bytes`."""
    parts, size = [], 0
    async for chunk in chunks:
        size += len(chunk)
        if size > max_bytes:
            raise ApiError(413, "upload_too_large", too_large_message(max_bytes))
        parts.append(chunk)
    return b"".join(parts)


async def _read_part(upload: StarletteUploadFile, max_bytes: int) -> bytes:
    await upload.seek(0)

    async def chunks() -> AsyncIterator[bytes]:
        while chunk := await upload.read(_CHUNK):
            yield chunk

    return await _bounded(chunks(), max_bytes)


async def _parse_form(request: Request) -> FormData:
    try:
        return await request.form()
    except HTTPException:
        raise
    except Exception as exc:  # as FastAPI answers a body it cannot parse
        raise HTTPException(400, "There was an error parsing the body") from exc


async def receive_image(
    request: Request, max_bytes: int, text_fields: Sequence[str] = ()
) -> ReceivedImage:
    """The image of a request: the `file` part of a form (and the form's `text_fields`),
    or the whole body of an `image/…` or `application/octet-stream` request. Raises a
    413 `ApiError` past `max_bytes`, a 422 for a form without `file` or one that repeats a
    field or sends a text field as a file, and a 415 for any other media type."""
    kind = media_type(request)
    if is_raw_image(kind):
        return ReceivedImage(await read_raw_body(request, max_bytes), raw=True)
    if kind not in FORM_TYPES:
        raise ApiError(
            415,
            "unsupported_media_type",
            f"Content-Type {kind!r} is not accepted: send multipart/form-data with the image as "
            "`file`, or the image itself as image/… or application/octet-stream",
        )
    form = await _parse_form(request)
    try:
        repeated = sorted({name for name in form.keys() if len(form.getlist(name)) > 1})
        if repeated:
            raise ApiError(
                422,
                "invalid_request",
                "; ".join(
                    f"{name}: given {len(form.getlist(name))} times, once expected"
                    for name in repeated
                ),
            )
        upload = form.get("file")
        if not isinstance(upload, StarletteUploadFile):
            raise ApiError(422, "invalid_request", MISSING_FILE)
        fields: dict[str, str] = {}
        for name in text_fields:
            value = form.get(name)
            if isinstance(value, StarletteUploadFile):
                raise ApiError(
                    422, "invalid_request", f"{name}: a text field is expected, not a file"
                )
            if value is not None:
                fields[name] = value
        return ReceivedImage(await _read_part(upload, max_bytes), raw=False, fields=fields)
    finally:
        await form.close()
