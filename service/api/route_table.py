"""The application's routes as one flat table, for the middleware that must know a
request's route before FastAPI routes it (which key it needs, before its body is read) and
for the `Allow` header of a 405 (every method its URL takes).

Each entry holds the route's path pattern (Starlette's converters, `{image_id:path}`), its
OpenAPI path (`/v1/images/{image_id}`), its methods and its dependencies; routers included
with a prefix are flattened (`fastapi.routing.iter_route_contexts`).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from starlette.routing import compile_path
from starlette.types import Scope

try:  # FastAPI ≥ 0.16x keeps included routers nested: flatten them as its OpenAPI does
    from fastapi.routing import iter_route_contexts as _flatten
except ImportError:  # pragma: no cover - older FastAPI lists every route in `app.routes`

    def _flatten(routes: Any) -> Any:
        return iter(routes)


@dataclass(frozen=True)
class RouteEntry:
    """One route: what a request's path and method are matched against."""

    path_regex: re.Pattern[str]
    path_format: str  # the path as OpenAPI writes it
    methods: frozenset[str]
    dependencies: tuple[Callable[..., Any], ...]  # the functions of its `Depends(…)`

    def match(self, path: str) -> dict[str, str] | None:
        """The path parameters when `path` is this route's, else None."""
        found = self.path_regex.match(path)
        return found.groupdict() if found else None


def route_table(app: Any) -> list[RouteEntry]:
    """The routes of `app` (a FastAPI or Starlette application), in routing order; built once."""
    cached = getattr(app.state, "route_table", None)
    if cached is not None:
        return cached
    table = []
    for route in _flatten(app.routes):
        path, methods = getattr(route, "path", None), getattr(route, "methods", None)
        if not path or not methods:
            continue
        original = getattr(route, "original_route", route)
        calls = tuple(
            d.dependency for d in getattr(original, "dependencies", ()) if d.dependency is not None
        )
        regex, path_format, _ = compile_path(path)
        table.append(
            RouteEntry(regex, getattr(route, "path_format", path_format), frozenset(methods), calls)
        )
    app.state.route_table = table
    return table


def request_path(scope: Scope) -> str:
    """The path routes are matched against (without the application's `root_path`)."""
    path, root = scope.get("path", ""), scope.get("root_path", "")
    return path[len(root) :] if root and path.startswith(root) else path


def route_for(app: Any, scope: Scope) -> RouteEntry | None:
    """The route a request of `scope` is dispatched to (its path and method), or None."""
    path = request_path(scope)
    for entry in route_table(app):
        if scope.get("method") in entry.methods and entry.match(path) is not None:
            return entry
    return None
