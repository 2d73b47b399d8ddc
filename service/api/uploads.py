"""Receiving uploaded images within a byte limit.

Two guards: `UploadLimitMiddleware` refuses a request body larger than the limit while it
arrives (from `Content-Length` when the client sends one, otherwise by counting the bytes
received), so an oversized upload is never buffered whole; `read_upload` then reads the
`file` part itself and checks its exact size. Both answer 413.
"""

from __future__ import annotations

from fastapi import HTTPException, UploadFile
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
            response = error_response(413, "upload_too_large", too_large_message(self.file_limit),
                                      headers={"Connection": "close"})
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
                    raise HTTPException(413, {"code": "upload_too_large",
                                              "message": too_large_message(self.file_limit)})
            return message

        await self.app(scope, limited_receive, send)


def read_upload(upload: UploadFile, max_bytes: int) -> bytes:
    """The bytes of an uploaded file, or a 413 `ApiError` when it exceeds `max_bytes`.

    Synchronous on purpose: endpoints that decode images run in the threadpool.
    """
    upload.file.seek(0)
    parts, size = [], 0
    while True:
        chunk = upload.file.read(_CHUNK)
        if not chunk:
            break
        size += len(chunk)
        if size > max_bytes:
            raise ApiError(413, "upload_too_large", too_large_message(max_bytes))
        parts.append(chunk)
    return b"".join(parts)
