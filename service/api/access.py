"""Access control: API keys sent as `Authorization: Bearer <key>`, and which web origins
may write.

When no key is configured everything is open. When keys are configured, writes (adding
and deleting images) always need one; reads and searches need one unless the
`public_search` setting is on. Keys are compared in constant time. `AccessMiddleware`
checks the key from the request's headers before the body is read, so an unauthenticated
upload is refused without being received or parsed (the endpoints' dependencies check it
again and declare it in the OpenAPI document).

A browser sends a form POST to any site without asking it first (no CORS preflight), so
any web page could add to or delete from a server on the visitor's machine: a write whose
`Origin` header names another site than the server's own is refused with 403 unless that
origin is listed in `VIEWFINDER_CORS_ORIGINS` (which also opens CORS to it).
"""

from __future__ import annotations

import hmac
from dataclasses import dataclass
from typing import Any, Literal
from urllib.parse import urlsplit

from fastapi import Depends, FastAPI, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.middleware.cors import CORSMiddleware
from starlette.types import ASGIApp, Receive, Scope, Send

from viewfinder.service.api.errors import ApiError, error_response
from viewfinder.service.api.route_table import RouteEntry, route_for, route_table

_bearer = HTTPBearer(auto_error=False, description="An API key from VIEWFINDER_API_KEYS.")

#: Name of the security scheme in the OpenAPI document.
SECURITY_SCHEME = "HTTPBearer"

Access = Literal["read", "write"]


@dataclass(frozen=True)
class AccessPolicy:
    """Who may do what."""

    keys: tuple[str, ...] = ()  # accepted API keys; empty = no access control
    public_search: bool = True  # searches and reads allowed without a key
    origins: tuple[str, ...] = ()  # web origins (`https://host:port`) allowed to write; `*` = any

    def is_valid(self, key: str | None) -> bool:
        """Whether `key` is one of the configured keys (constant time in the key's content)."""
        if key is None:
            return False
        candidate = key.encode()
        # Compare against every key, without stopping at the first match.
        matches = [hmac.compare_digest(candidate, k.encode()) for k in self.keys]
        return any(matches)

    def needs_key(self, access: Access) -> bool:
        return bool(self.keys) and (access == "write" or not self.public_search)

    def check(self, key: str | None, write: bool) -> None:
        """Raise a 401 `ApiError` unless `key` may write (`write`) or read."""
        if not self.needs_key("write" if write else "read"):
            return
        if not self.is_valid(key):
            raise ApiError(
                401,
                "unauthorized",
                "a valid API key is required (Authorization: Bearer <key>)"
                if key is None
                else "invalid API key",
                headers={"WWW-Authenticate": "Bearer"},
            )

    def check_origin(self, origin: str | None, host: str | None) -> None:
        """Raise a 403 `ApiError` unless a write from a page of `origin` (the `Origin`
        header; None when the client is no browser) to the server at `host` (the `Host`
        header) is allowed: no origin, the server's own, or a listed one."""
        if origin is None or "*" in self.origins or origin in self.origins:
            return
        if host is not None and urlsplit(origin).netloc.lower() == host.lower():
            return  # the service's own web page
        raise ApiError(
            403,
            "cross_origin_forbidden",
            f"writes from web pages of {origin} are not allowed "
            "(list the origin in VIEWFINDER_CORS_ORIGINS to allow them)",
        )


def _policy(request: Request) -> AccessPolicy:
    return request.app.state.access


def require_reader(
    request: Request, credentials: HTTPAuthorizationCredentials | None = Depends(_bearer)
) -> None:
    """Dependency of the read and search endpoints."""
    _policy(request).check(credentials.credentials if credentials else None, write=False)


def require_writer(
    request: Request, credentials: HTTPAuthorizationCredentials | None = Depends(_bearer)
) -> None:
    """Dependency of the endpoints that change the collection."""
    _policy(request).check(credentials.credentials if credentials else None, write=True)


def route_access(route: RouteEntry | None) -> Access | None:
    """Whether `route` reads or writes the collection (from its access dependency), or None
    for a route open to all (the web page, `/healthz`, the documentation)."""
    calls = route.dependencies if route is not None else ()
    if require_writer in calls:
        return "write"
    if require_reader in calls:
        return "read"
    return None


def bearer_key(authorization: str | None) -> str | None:
    """The key of an `Authorization: Bearer <key>` header, None for any other."""
    scheme, _, key = (authorization or "").partition(" ")
    return key.strip() or None if scheme.lower() == "bearer" else None


class AccessMiddleware:
    """ASGI middleware applying the app's `AccessPolicy` (`app.state.access`) from the
    request's headers alone, before any of its body is read: the key of every read or
    write route, the origin of every write."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        access = route_access(route_for(scope["app"], scope)) if scope["type"] == "http" else None
        if access is not None:
            policy: AccessPolicy = scope["app"].state.access
            headers = {
                k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]
            }
            try:
                if access == "write":
                    policy.check_origin(headers.get("origin"), headers.get("host"))
                policy.check(bearer_key(headers.get("authorization")), write=access == "write")
            except ApiError as exc:
                # The body is left unread: the connection cannot carry another request.
                extra = (
                    {"Connection": "close"} if scope["method"] in ("POST", "PUT", "PATCH") else {}
                )
                response = error_response(
                    exc.status, exc.code, exc.message, {**(exc.headers or {}), **extra}
                )
                await response(scope, receive, send)
                return
        await self.app(scope, receive, send)


def install_access(app: FastAPI, policy: AccessPolicy) -> None:
    """Apply `policy` to `app`: the middleware, and CORS for the listed origins (add it
    after the middleware that must run inside it)."""
    app.state.access = policy
    app.add_middleware(AccessMiddleware)
    if policy.origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=list(policy.origins),
            allow_methods=["GET", "POST", "DELETE"],
            allow_headers=["Authorization", "Content-Type", "If-None-Match"],
            expose_headers=["ETag", "Retry-After", "WWW-Authenticate"],
            max_age=600,
        )


def document_access(schema: dict[str, Any], app: FastAPI, policy: AccessPolicy) -> dict[str, Any]:
    """`schema` (the OpenAPI document of `app`) with each operation's `security` as
    `policy` has it: a key on the operations that need one, none on the others, and the
    bearer scheme only when some operation uses it."""
    used = False
    for route in route_table(app):
        access = route_access(route)
        operations = schema.get("paths", {}).get(route.path_format, {})
        for method in route.methods:
            operation = operations.get(method.lower())
            if operation is None:
                continue
            if access is not None and policy.needs_key(access):
                operation["security"] = [{SECURITY_SCHEME: []}]
                used = True
            else:
                operation.pop("security", None)
    if not used:
        schemes = schema.get("components", {}).get("securitySchemes", {})
        schemes.pop(SECURITY_SCHEME, None)
        if not schemes:
            schema.get("components", {}).pop("securitySchemes", None)
    return schema
