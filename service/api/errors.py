"""How failures become HTTP responses: one JSON shape, `{"error": {"code", "message"}}`.

This is the only place where engine exceptions are mapped to status codes:

| exception                         | status | code               |
|-----------------------------------|--------|--------------------|
| `ImageTooLargeError`              | 413    | `image_too_large`  |
| `ImageDecodeError`                | 422    | `invalid_image`    |
| `RequestValidationError`          | 422    | `invalid_request`  |
| `ApiError` (raised by endpoints)  | its own| its own            |
| Starlette `HTTPException` (404…)  | its own| from the status    |
| a storage fault (`storage_fault`): no space left | 507 | `insufficient_storage` |
| … a read-only index               | 503    | `read_only`        |
| … a lock held too long            | 503    | `busy` (`Retry-After`) |
| … an index that cannot be reached or read | 503 | `unavailable` (`Retry-After`) |
| anything else                     | 500    | `internal_error`, generic message, traceback logged |

No response body ever carries a traceback. `ServerErrorBoundary` answers the last two
rows itself instead of letting the exception reach the server, so the connection stays
usable (uvicorn closes a keep-alive connection when an application raises), and a 405
lists in `Allow` every method its URL takes, not only those of the first route matched.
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
from starlette.types import Message, Receive, Scope, Send

from viewfinder.indexer.decode import ImageDecodeError, ImageTooLargeError
from viewfinder.service.api.asgi import HttpMiddleware
from viewfinder.service.api.route_table import request_path, route_table
from viewfinder.service.api.schemas import ErrorBody
from viewfinder.service.search.sharded_view import ShardUnavailable
from viewfinder.storage.catalogue import is_storable_image_id
from viewfinder.storage.database import FaultKind, StorageFault, storage_fault

logger = logging.getLogger("viewfinder.service")


def _documented(*statuses: tuple[int, str]) -> dict[int | str, dict[str, Any]]:
    return {
        status: {"model": ErrorBody, "description": description} for status, description in statuses
    }


#: The error responses every endpoint may give, for the OpenAPI document.
ErrorBodyResponses: dict[int | str, dict[str, Any]] = _documented(
    (401, "Missing or invalid API key"),
    (404, "Unknown image"),
    (413, "Upload or image too large"),
    (422, "Invalid image or parameters"),
    (500, "A fault of the server (the message is generic)"),
    (
        503,
        "The index is read-only (a write), locked by another writer, cannot be reached or is not "
        "ready yet (no index or no vocabulary: `index_not_ready`); see `Retry-After`",
    ),
    (507, "No space left for the index: nothing was written"),
)
#: … and those of the endpoints that read a multipart body …
MultipartErrorResponses = _documented((400, "The body is not valid multipart/form-data"))
#: … and those of the endpoints that change the collection.
WriteErrorResponses = _documented(
    (403, "A cross-origin write from an origin not allowed (`VIEWFINDER_CORS_ORIGINS`)")
)


class ApiError(Exception):
    """An expected failure an endpoint reports to the client."""

    def __init__(
        self, status: int, code: str, message: str, headers: dict[str, str] | None = None
    ) -> None:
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


def error_response(
    status: int, code: str, message: str, headers: dict[str, str] | None = None
) -> JSONResponse:
    """The JSON error body every failure uses."""
    return JSONResponse(
        {"error": {"code": code, "message": message}}, status_code=status, headers=headers
    )


#: Status, code, message and `Retry-After` (seconds) of each storage fault.
_FAULT_RESPONSES: dict[FaultKind, tuple[int, str, str, int | None]] = {
    FaultKind.NO_SPACE: (
        507,
        "insufficient_storage",
        "no space is left for the index: nothing was written (searches and reads still work)",
        None,
    ),
    FaultKind.READ_ONLY: (
        503,
        "read_only",
        "the index is read-only (its file, folder or database cannot be "
        "written): nothing was written (searches and reads still work)",
        None,
    ),
    FaultKind.BUSY: (503, "busy", "the index is locked by another writer: retry shortly", 1),
    FaultKind.UNAVAILABLE: (
        503,
        "unavailable",
        "the index cannot be reached or read at the moment",
        5,
    ),
}


def fault_response(fault: StorageFault) -> JSONResponse:
    """The answer to a storage fault (the driver's own words are logged, not sent: they can
    name files and servers)."""
    status, code, message, retry_after = _FAULT_RESPONSES[fault.kind]
    logger.warning("storage fault (%s): %s", fault.kind.value, fault.detail)
    return error_response(
        status,
        code,
        message,
        headers={"Retry-After": str(retry_after)} if retry_after is not None else None,
    )


def unexpected_error_response(method: str, path: str, exc: BaseException) -> JSONResponse:
    """The answer to an exception no handler expected: a storage fault's, or a generic 500
    (the traceback goes to the log)."""
    fault = storage_fault(exc)
    if fault is not None:
        return fault_response(fault)
    logger.error("unhandled error on %s %s", method, path, exc_info=exc)
    return error_response(500, "internal_error", "internal server error")


def _code_for(status: int) -> str:
    try:
        return HTTPStatus(status).phrase.lower().replace(" ", "_").replace("-", "_")
    except ValueError:
        return "error"


def _validation_message(errors: list[dict[str, Any]]) -> str:
    parts = []
    for error in errors[:5]:
        where = ".".join(str(p) for p in error.get("loc", ()) if p not in ("body",))
        parts.append(
            f"{where}: {error.get('msg', 'invalid')}" if where else str(error.get("msg", "invalid"))
        )
    return "; ".join(parts) or "invalid request"


def allowed_methods(app: Any, scope: Scope) -> list[str]:
    """The methods the URL of `scope` takes: those of every route its path matches (a route
    given an image id outside the grammar, which only ever answers 422, left out while
    another route takes the URL)."""
    path = request_path(scope)
    matching = [
        (entry.methods, params.get("image_id") is None or is_storable_image_id(params["image_id"]))
        for entry in route_table(app)
        for params in [entry.match(path)]
        if params is not None
    ]
    usable = [methods for methods, valid in matching if valid] or [
        methods for methods, _ in matching
    ]
    allowed = set().union(*usable)
    order = ["GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"]
    return sorted(allowed, key=lambda m: order.index(m) if m in order else len(order))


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

    @app.exception_handler(ShardUnavailable)
    async def _shard(_: Request, exc: ShardUnavailable) -> JSONResponse:
        return error_response(503, "shard_unavailable", str(exc), {"Retry-After": "5"})

    @app.exception_handler(RequestValidationError)
    async def _invalid(_: Request, exc: RequestValidationError) -> JSONResponse:
        return error_response(422, "invalid_request", _validation_message(list(exc.errors())))

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        fault = storage_fault(exc) if exc.status_code == 400 else None
        if fault is not None:  # the body could not be spooled to disk while it was parsed
            return fault_response(fault)
        code, message = _code_for(exc.status_code), exc.detail
        if isinstance(exc.detail, dict):  # raised with an explicit code (see `uploads`)
            code, message = str(exc.detail.get("code", code)), exc.detail.get("message")
        if not isinstance(message, str) or not message:
            message = code.replace("_", " ")
        headers = dict(getattr(exc, "headers", None) or {})
        if exc.status_code == 405:
            allowed = allowed_methods(request.app, request.scope)
            headers["Allow"] = ", ".join(allowed)
            message = f"{request.method} is not allowed here; allowed: {', '.join(allowed)}"
        return error_response(exc.status_code, code, message, headers or None)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        return unexpected_error_response(request.method, request.url.path, exc)


class ServerErrorBoundary(HttpMiddleware):
    """ASGI middleware answering any exception that escapes the application (a bug, a
    storage fault) itself, with `unexpected_error_response`, instead of letting it reach the
    server: Starlette's own handler answers and then re-raises, and uvicorn then closes the
    connection. An exception after the response has started is logged and the response
    cut short (nothing else can be done with it)."""

    async def handle(self, scope: Scope, receive: Receive, send: Send) -> None:
        started = False

        async def tracked_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, tracked_send)
        except Exception as exc:  # noqa: BLE001 — the boundary: every exception ends here
            if started:
                logger.error(
                    "error after the response started on %s %s",
                    scope.get("method"),
                    scope.get("path"),
                    exc_info=exc,
                )
                return
            response = unexpected_error_response(
                scope.get("method", ""), scope.get("path", ""), exc
            )
            await response(scope, receive, send)
