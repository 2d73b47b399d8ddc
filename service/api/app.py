"""The FastAPI application: `create_app(settings)`, and `app_from_environment` for uvicorn.

The index is opened once per process, at start-up (the lifespan), and closed at shutdown;
one that does not exist yet, or has no vocabulary, is opened as soon as it can be searched
(`viewfinder.service.api.readiness`): until then `/readyz` and the index's endpoints answer
503. Run one process with `viewfinder serve`, or several with
`uvicorn --factory viewfinder.service.api.app:app_from_environment --workers N`, the settings
then coming from `VIEWFINDER_*` variables (see `viewfinder.service.api.settings`).
"""

from __future__ import annotations

import os
import threading
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from importlib import metadata, resources

from fastapi import FastAPI, Request
from fastapi.responses import HTMLResponse, JSONResponse

from viewfinder.indexer.decode import DecodeOptions
from viewfinder.service.api import routes as api
from viewfinder.service.api.access import AccessPolicy, install_access
from viewfinder.service.api.access_log import install_access_log
from viewfinder.service.api.errors import ServerErrorBoundary, install_error_handlers
from viewfinder.service.api.metrics import install_metrics
from viewfinder.service.api.openapi import install_documentation
from viewfinder.service.api.readiness import IndexGate, Readiness
from viewfinder.service.api.schemas import Health
from viewfinder.service.api.settings import Settings
from viewfinder.service.api.uploads import MULTIPART_OVERHEAD, UploadLimitMiddleware
from viewfinder.service.api.web_security import SecurityHeadersMiddleware, page_headers
from viewfinder.service.search.index_location import AnyIndex, ShardServing
from viewfinder.service.search.query import single_threaded_blas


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
    return (
        resources.files("viewfinder.service.api")
        .joinpath("static/index.html")
        .read_text(encoding="utf-8")
    )


def create_app(settings: Settings, index: AnyIndex | None = None) -> FastAPI:
    """Build the application for `settings`; `index` (an already open index) is for embedding."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        gate = IndexGate(
            settings.index,
            input_limits(settings),
            settings.index_recheck_seconds,
            settings.build_command,
            index,
            ShardServing(
                settings.cluster, settings.shard_deadline_seconds, settings.partial_results
            ),
            settings.resident_postings,
        )
        gate.check()
        app.state.gate = gate
        # Images decoded and searched at once: the work is CPU-bound, one per core.
        app.state.jobs = threading.BoundedSemaphore(
            settings.max_parallel_jobs or os.cpu_count() or 1
        )
        try:
            with single_threaded_blas():  # small products: see `single_threaded_blas`
                yield
        finally:
            gate.close()

    app = FastAPI(
        title="Viewfinder",
        version=_version(),
        lifespan=lifespan,
        description="Find the images of a collection that show the same object or place as a "
        "photo, and where: a ranked list with the transform and outline of each hit. "
        'Errors have the body `{"error": {"code", "message"}}`.',
        docs_url=None,
        openapi_url="/openapi.json",
        redoc_url=None,
    )
    app.state.settings = settings
    install_error_handlers(app)
    app.add_middleware(
        UploadLimitMiddleware,
        max_body_bytes=settings.max_upload_bytes + MULTIPART_OVERHEAD,
        file_limit=settings.max_upload_bytes,
    )
    # Each middleware added wraps the previous ones: keys and origins are checked before the
    # body is read, CORS answers preflights before them, the boundary answers any exception.
    install_access(
        app,
        AccessPolicy(
            keys=settings.key_list,
            public_search=settings.public_search,
            origins=settings.origin_list,
        ),
    )
    app.add_middleware(ServerErrorBoundary)
    app.add_middleware(SecurityHeadersMiddleware)
    install_metrics(app)  # outermost: counts every answer, rejections included
    install_access_log(app, settings.access_log)
    app.include_router(api.router)
    install_documentation(app, settings)
    page = web_page()
    headers = page_headers(page)

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    def index_page() -> HTMLResponse:
        return HTMLResponse(page, headers=headers)

    @app.get("/healthz", response_model=Health, summary="Liveness: the process answers")
    def healthz() -> Health:
        return Health(status="ok")

    @app.get(
        "/readyz",
        response_model=Readiness,
        summary="Readiness: the index can be searched",
        responses={503: {"model": Readiness, "description": "Not ready, and why"}},
    )
    def readyz(request: Request) -> JSONResponse:
        """200 once the index is open, holds a vocabulary and answers a read; 503 with the
        reason until then (an index built meanwhile is picked up within seconds)."""
        readiness: Readiness = request.app.state.gate.readiness()
        body = readiness.model_dump(exclude={"shards"} if readiness.shards is None else None)
        return JSONResponse(body, status_code=200 if readiness.ready else 503)

    return app


def app_from_environment() -> FastAPI:
    """Factory for `uvicorn --factory`: the settings come from `VIEWFINDER_*` variables."""
    return create_app(Settings())
