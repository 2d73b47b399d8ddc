"""Structured access logs: one JSON line per HTTP request, when `VIEWFINDER_ACCESS_LOG=json`.

Each line goes to the `viewfinder.access` logger (stderr by default) and holds `time` (UTC,
ISO 8601), `method`, `path` (without the query string, which may carry nothing secret but
is long), `route` (the template, as in the metrics), `status`, `duration_ms` and `client`
(address of the peer). No header and no body is logged: keys never reach the log.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from datetime import datetime, timezone

from fastapi import FastAPI
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from viewfinder.service.api.asgi import HttpMiddleware
from viewfinder.service.api.metrics import route_template

LOGGER_NAME = "viewfinder.access"
#: Values of the `access_log` setting.
ACCESS_LOG_FORMATS = ("", "json")


def access_logger() -> logging.Logger:
    """The access logger, writing bare lines to stderr unless the application configured it."""
    logger = logging.getLogger(LOGGER_NAME)
    if not logger.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(message)s"))
        logger.addHandler(handler)
        logger.setLevel(logging.INFO)
        logger.propagate = False
    return logger


def access_record(scope: Scope, status: int, seconds: float) -> dict[str, object]:
    """The fields of one line."""
    client = scope.get("client")
    return {
        "time": datetime.now(timezone.utc).isoformat(timespec="milliseconds"),
        "method": scope.get("method", ""),
        "path": scope.get("path", ""),
        "route": route_template(scope),
        "status": status,
        "duration_ms": round(seconds * 1e3, 3),
        "client": client[0] if client else None,
    }


class JsonAccessLogMiddleware(HttpMiddleware):
    """Pure ASGI middleware logging `access_record` of each HTTP request as one JSON line."""

    def __init__(self, app: ASGIApp) -> None:
        super().__init__(app)
        self.logger = access_logger()

    async def handle(self, scope: Scope, receive: Receive, send: Send) -> None:
        start = time.perf_counter()
        status = 500

        async def observed(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, observed)
        finally:
            self.logger.info(json.dumps(access_record(scope, status, time.perf_counter() - start)))


def install_access_log(app: FastAPI, log_format: str) -> None:
    """Log each request of `app` as `log_format` says: "json" one line each, "" nothing."""
    if log_format == "json":
        app.add_middleware(JsonAccessLogMiddleware)
