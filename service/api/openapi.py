"""The API's description of itself: the OpenAPI document, made true to the server's
settings, and the `/docs` page that shows it with the Swagger UI kept in the package
(`static/swagger-ui-bundle.js`, `static/swagger-ui.css`: Swagger UI 5, Apache-2.0, see
`static/swagger-ui-LICENSE`), so that the page needs no other site.

FastAPI derives the document from the routes; what the routes cannot state is added here:
which operations need a key with this server's keys (`access.document_access`), the image-id
grammar and the metadata limits of `viewfinder.storage.catalogue`, and the server's own
`max_top_k`.
"""

from __future__ import annotations

import copy
from functools import cache
from importlib import resources
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse, Response

from viewfinder.service.api.access import AccessPolicy, document_access
from viewfinder.service.api.errors import not_found
from viewfinder.service.api.settings import Settings
from viewfinder.service.api.web_security import page_headers
from viewfinder.storage.catalogue import (
    IMAGE_ID_PATTERN,
    MAX_IMAGE_ID_LENGTH,
    MAX_METADATA_BYTES,
    MAX_METADATA_DEPTH,
    MAX_METADATA_INTEGER_DIGITS,
    MAX_METADATA_KEYS,
    MAX_METADATA_STRING_LENGTH,
    MAX_METADATA_TEXT_BYTES,
)

#: The image-id grammar in words, for the document.
IMAGE_ID_RULES = (
    f"1–{MAX_IMAGE_ID_LENGTH} characters of Unicode text; no control character and no `\\`; "
    "no space at either end; `/`-separated segments, none empty, `.` or `..`; the last one, "
    "when there are several, other than `thumbnail`. Percent-encode it in URLs. Any other id "
    "is refused with 422."
)
#: The metadata limits in words.
METADATA_RULES = (
    f"A JSON object (absent or empty: `{{}}`) of at most {MAX_METADATA_BYTES} bytes as compact "
    f"UTF-8 JSON ({MAX_METADATA_TEXT_BYTES} as sent), "
    f"{MAX_METADATA_DEPTH} levels of nesting, {MAX_METADATA_KEYS} keys in all, strings of "
    f"{MAX_METADATA_STRING_LENGTH} characters and integers of {MAX_METADATA_INTEGER_DIGITS} "
    "digits; no `NaN`, no infinity, no key given twice. Anything else is refused with 422."
)

_ASSETS = {
    "swagger-ui-bundle.js": "text/javascript; charset=utf-8",
    "swagger-ui.css": "text/css; charset=utf-8",
}
_FAVICON = (
    "data:image/svg+xml,%3Csvg xmlns='http://www.w3.org/2000/svg' viewBox='0 0 16 16'%3E"
    "%3Crect x='1.5' y='1.5' width='13' height='13' rx='2' fill='none' stroke='%23e8553d' "
    "stroke-width='2'/%3E%3C/svg%3E"
)


@cache
def _asset(name: str) -> bytes:
    return resources.files("viewfinder.service.api").joinpath(f"static/{name}").read_bytes()


def _parameters(operation: dict[str, Any], name: str) -> list[dict[str, Any]]:
    return [p for p in operation.get("parameters", []) if p.get("name") == name]


def _form_properties(schema: dict[str, Any], operation: dict[str, Any]) -> dict[str, Any]:
    """The properties of an operation's multipart form (FastAPI puts them in a component)."""
    body = (
        operation.get("requestBody", {})
        .get("content", {})
        .get("multipart/form-data", {})
        .get("schema", {})
    )
    if "$ref" in body:
        body = schema["components"]["schemas"][body["$ref"].rsplit("/", 1)[-1]]
    return body.get("properties", {})


def true_document(
    schema: dict[str, Any], app: FastAPI, settings: Settings, policy: AccessPolicy
) -> dict[str, Any]:
    """`schema`, FastAPI's document of `app`, with what the routes cannot state (see the
    module's docstring)."""
    schema = document_access(copy.deepcopy(schema), app, policy)
    for operations in schema.get("paths", {}).values():
        for operation in operations.values():
            for parameter in _parameters(operation, "image_id"):
                said = parameter.get("description") if parameter.get("in") == "query" else None
                parameter["description"] = (
                    f"{said} {IMAGE_ID_RULES}" if said else f"The image's id: {IMAGE_ID_RULES}"
                )
                parameter["schema"].update(pattern=IMAGE_ID_PATTERN, maxLength=MAX_IMAGE_ID_LENGTH)
            for parameter in _parameters(operation, "metadata"):
                parameter["description"] = (
                    f"{parameter.get('description', '')} {METADATA_RULES}".strip()
                )
                # Its maximum length: the route's.
                parameter["schema"].update(contentMediaType="application/json")
            for parameter in _parameters(operation, "top_k"):
                parameter["schema"]["maximum"] = settings.max_top_k
            form = _form_properties(schema, operation)
            if "image_id" in form:
                form["image_id"]["description"] = (
                    f"Id to store it under (empty or absent: a new id): {IMAGE_ID_RULES}"
                )
                for variant in form["image_id"].get("anyOf", [form["image_id"]]):
                    if variant.get("type") == "string":
                        variant.update(
                            pattern=f"^$|{IMAGE_ID_PATTERN}", maxLength=MAX_IMAGE_ID_LENGTH
                        )
            if "metadata" in form:
                form["metadata"]["description"] = (
                    f"Kept with the image and returned with it. {METADATA_RULES}"
                )
                for variant in form["metadata"].get("anyOf", [form["metadata"]]):
                    if variant.get("type") == "string":
                        variant.update(
                            maxLength=MAX_METADATA_TEXT_BYTES, contentMediaType="application/json"
                        )
    return schema


def install_documentation(app: FastAPI, settings: Settings) -> None:
    """Serve `app`'s true document at `/openapi.json` (`app.openapi_url`) and the Swagger UI
    page at `/docs` with the package's own assets (create `app` with `docs_url=None`)."""
    generated = app.openapi
    document: dict[str, Any] = {}

    def openapi() -> dict[str, Any]:
        if not document:
            document.update(true_document(generated(), app, settings, app.state.access))
        return document

    app.openapi = openapi  # type: ignore[method-assign]

    @app.get("/docs", response_class=HTMLResponse, include_in_schema=False)
    def docs() -> HTMLResponse:
        page = get_swagger_ui_html(
            openapi_url=app.openapi_url or "/openapi.json",
            title=f"{app.title} — API",
            swagger_js_url="/docs/swagger-ui-bundle.js",
            swagger_css_url="/docs/swagger-ui.css",
            swagger_favicon_url=_FAVICON,
        )
        html = page.body.decode()
        # Swagger UI sets style attributes on the elements it draws.
        return HTMLResponse(
            html,
            headers=page_headers(html, scripts=("'self'",), styles=("'self'", "'unsafe-inline'")),
        )

    @app.get("/docs/{asset}", include_in_schema=False)
    def docs_asset(asset: str) -> Response:
        if asset not in _ASSETS:
            raise not_found(f"documentation asset {asset!r}")
        return Response(
            _asset(asset),
            media_type=_ASSETS[asset],
            headers={"Cache-Control": "public, max-age=86400"},
        )
