"""How failures become HTTP responses: one JSON shape, `{"error": {"code", "message"}}`.

This is the only place where engine exceptions are mapped to status codes:

| exception                         | status | code               |
|-----------------------------------|--------|--------------------|
| `ImageTooLargeError`              | 413    | `image_too_large`  |
| `ImageDecodeError`                | 422    | `invalid_image`    |
| `RequestValidationError`          | 422    | `invalid_request`  |
| `ApiError` (raised by endpoints)  | its own| its own            |
| Starlette `HTTPException` (404…)  | its own| from the status    |
| anything else                     | 500    | `internal_error`, generic message, traceback logged |

No response body ever carries a traceback.
"""

from __future__ import annotations

import logging
import re
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from viewfinder.indexer.decode import ImageDecodeError, ImageTooLargeError
from viewfinder.service.api.schemas import ErrorBody

logger = logging.getLogger("viewfinder.service")

#: The error responses every endpoint may give, for the OpenAPI document.
ErrorBodyResponses: dict[int | str, dict[str, Any]] = {
    status: {"model": ErrorBody, "description": description} for status, description in (
        (401, "Missing or invalid API key"), (404, "Unknown image"), (413, "Upload or image too large"),
        (422, "Invalid image or parameters"))}


class ApiError(Exception):
    """An expected failure an endpoint reports to the client."""

    def __init__(self, status: int, code: str, message: str, headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.headers = headers


def not_found(what: str) -> ApiError:
    return ApiError(404, "not_found", f"{what} not found")


#: Object addresses Pillow puts in some messages ("cannot identify image file <_io.BytesIO …>").
_OBJECT_REPR = re.compile(r"\s*<[\w.]+ object at 0x[0-9a-fA-F]+>")


def image_error_message(exc: Exception) -> str:
    """The message of a decoding error, without Python object representations."""
    return _OBJECT_REPR.sub("", str(exc)).strip() or "cannot decode image"


def error_response(status: int, code: str, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
    """The JSON error body every failure uses."""
    return JSONResponse({"error": {"code": code, "message": message}}, status_code=status, headers=headers)


def _code_for(status: int) -> str:
    try:
        return HTTPStatus(status).phrase.lower().replace(" ", "_").replace("-", "_")
    except ValueError:
        return "error"


def _validation_message(errors: list[dict[str, Any]]) -> str:
    parts = []
    for error in errors[:5]:
        where = ".".join(str(p) for p in error.get("loc", ()) if p not in ("body",))
        parts.append(f"{where}: {error.get('msg', 'invalid')}" if where else str(error.get("msg", "invalid")))
    return "; ".join(parts) or "invalid request"


def install_error_handlers(app: FastAPI) -> None:
    """Register the handlers that give every error the same shape."""

    @app.exception_handler(ApiError)
    async def _api_error(_: Request, exc: ApiError) -> JSONResponse:
        return error_response(exc.status, exc.code, exc.message, exc.headers)

    @app.exception_handler(ImageTooLargeError)
    async def _too_large(_: Request, exc: ImageTooLargeError) -> JSONResponse:
        return error_response(413, "image_too_large", image_error_message(exc))

    @app.exception_handler(ImageDecodeError)
    async def _undecodable(_: Request, exc: ImageDecodeError) -> JSONResponse:
        return error_response(422, "invalid_image", image_error_message(exc))

    @app.exception_handler(RequestValidationError)
    async def _invalid(_: Request, exc: RequestValidationError) -> JSONResponse:
        return error_response(422, "invalid_request", _validation_message(list(exc.errors())))

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        code, message = _code_for(exc.status_code), exc.detail
        if isinstance(exc.detail, dict):  # raised with an explicit code (see `uploads`)
            code, message = str(exc.detail.get("code", code)), exc.detail.get("message")
        if not isinstance(message, str) or not message:
            message = code.replace("_", " ")
        return error_response(exc.status_code, code, message, getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        logger.error("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
        return error_response(500, "internal_error", "internal server error")
