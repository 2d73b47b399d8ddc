"""The FastAPI application: `create_app(settings)`, and `app_from_environment` for uvicorn.

The index is opened once per process, at start-up (the lifespan), and closed at shutdown.
Run one process with `viewfinder serve`, or several with
`uvicorn --factory viewfinder.service.api.app:app_from_environment --workers N`, the settings then coming
from `VIEWFINDER_*` variables (see `viewfinder.service.api.settings`).
"""

from __future__ import annotations

import os
import threading
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from importlib import metadata, resources

from fastapi import FastAPI, Request
from fastapi.responses import HTMLResponse

from viewfinder.indexer.decode import DecodeOptions
from viewfinder.service.api import routes as api
from viewfinder.service.api.access import AccessPolicy
from viewfinder.service.api.errors import ApiError, install_error_handlers
from viewfinder.service.api.schemas import Health
from viewfinder.service.api.settings import Settings
from viewfinder.service.api.uploads import MULTIPART_OVERHEAD, UploadLimitMiddleware
from viewfinder.service.search.query import single_threaded_blas
from viewfinder.service.search.visual_index import VisualIndex


def input_limits(settings: Settings) -> DecodeOptions:
    """What the server accepts (the index decides how accepted images are described)."""
    return DecodeOptions(max_pixels=settings.max_pixels)


def _version() -> str:
    try:
        return metadata.version("viewfinder")
    except metadata.PackageNotFoundError:
        return "0"


def web_page() -> str:
    """The single-page web client (`service/static/index.html`)."""
    return resources.files("viewfinder.service.api").joinpath("static/index.html").read_text(encoding="utf-8")


def create_app(settings: Settings, index: VisualIndex | None = None) -> FastAPI:
    """Build the application for `settings`; `index` (an already open index) is for embedding."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        opened = index if index is not None else VisualIndex.open(settings.index, input_limits(settings))
        app.state.index = opened
        # Images decoded and searched at once: the work is CPU-bound, one per core.
        app.state.jobs = threading.BoundedSemaphore(settings.max_parallel_jobs or os.cpu_count() or 1)
        try:
            with single_threaded_blas():  # small products: see `single_threaded_blas`
                yield
        finally:
            if index is None:
                opened.close()

    app = FastAPI(title="Viewfinder", version=_version(), lifespan=lifespan,
                  description="Find the images of a collection that show the same object or place as a "
                              "photo, and where: a ranked list with the transform and outline of each hit. "
                              "Errors have the body `{\"error\": {\"code\", \"message\"}}`.",
                  docs_url="/docs", openapi_url="/openapi.json", redoc_url=None)
    app.state.settings = settings
    app.state.access = AccessPolicy(keys=settings.key_list, public_search=settings.public_search)
    install_error_handlers(app)
    app.add_middleware(UploadLimitMiddleware, max_body_bytes=settings.max_upload_bytes + MULTIPART_OVERHEAD,
                       file_limit=settings.max_upload_bytes)
    app.include_router(api.router)
    page = web_page()

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    def index_page() -> HTMLResponse:
        return HTMLResponse(page, headers={"Cache-Control": "no-cache"})

    @app.get("/healthz", response_model=Health, summary="Liveness and index readability")
    def healthz(request: Request) -> Health:
        try:
            request.app.state.index.ping()
        except Exception as exc:  # noqa: BLE001 — any failure to read the index means unhealthy
            raise ApiError(503, "unavailable", "the index cannot be read") from exc
        return Health(status="ok")

    return app


def app_from_environment() -> FastAPI:
    """Factory for `uvicorn --factory`: the settings come from `VIEWFINDER_*` variables."""
    return create_app(Settings())
