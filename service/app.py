"""The FastAPI application: `create_app(settings)`, and `app_from_environment` for uvicorn.

The index is opened once per process, at start-up (the lifespan), and closed at shutdown.
Run one process with `viewfinder serve`, or several with
`uvicorn --factory service.app:app_from_environment --workers N`, the settings then coming
from `VIEWFINDER_*` variables (see `service.settings`).
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from importlib import metadata, resources

from fastapi import FastAPI, Request
from fastapi.responses import HTMLResponse

from indexer.decode import DecodeOptions
from indexer.features import FeatureOptions
from indexer.indexing import IndexingOptions
from service import api
from service.access import AccessPolicy
from service.http_errors import ApiError, install_error_handlers
from service.index_service import IndexService, ServiceOptions
from service.schemas import Health
from service.settings import Settings
from service.uploads import MULTIPART_OVERHEAD, UploadLimitMiddleware


def service_options(settings: Settings) -> ServiceOptions:
    """Map the settings onto the engine's options (defaults live in the dataclasses)."""
    return ServiceOptions(indexing=IndexingOptions(
        features=FeatureOptions(decode=DecodeOptions(max_pixels=settings.max_pixels))))


def _version() -> str:
    try:
        return metadata.version("viewfinder")
    except metadata.PackageNotFoundError:
        return "0"


def web_page() -> str:
    """The single-page web client (`service/static/index.html`)."""
    return resources.files("service").joinpath("static/index.html").read_text(encoding="utf-8")


def create_app(settings: Settings, service: IndexService | None = None) -> FastAPI:
    """Build the application for `settings`; `service` (an already open index) is for embedding."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        opened = service if service is not None else IndexService.open(settings.index, service_options(settings))
        app.state.service = opened
        try:
            yield
        finally:
            if service is None:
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
            request.app.state.service.ping()
        except Exception as exc:  # noqa: BLE001 — any failure to read the index means unhealthy
            raise ApiError(503, "unavailable", "the index cannot be read") from exc
        return Health(status="ok")

    return app


def app_from_environment() -> FastAPI:
    """Factory for `uvicorn --factory`: the settings come from `VIEWFINDER_*` variables."""
    return create_app(Settings())
