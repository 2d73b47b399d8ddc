"""Access control: API keys sent as `Authorization: Bearer <key>`.

When no key is configured everything is open. When keys are configured, writes (adding
and deleting images) always need one; reads and searches need one unless the
`public_search` setting is on. Keys are compared in constant time.
"""

from __future__ import annotations

import hmac
from dataclasses import dataclass

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from viewfinder.service.api.errors import ApiError

_bearer = HTTPBearer(auto_error=False, description="An API key from VIEWFINDER_API_KEYS.")


@dataclass(frozen=True)
class AccessPolicy:
    """Who may do what."""

    keys: tuple[str, ...] = ()  # accepted API keys; empty = no access control
    public_search: bool = True  # searches and reads allowed without a key

    def is_valid(self, key: str | None) -> bool:
        """Whether `key` is one of the configured keys (constant time in the key's content)."""
        if key is None:
            return False
        candidate = key.encode()
        # Compare against every key, without stopping at the first match.
        matches = [hmac.compare_digest(candidate, k.encode()) for k in self.keys]
        return any(matches)

    def check(self, key: str | None, write: bool) -> None:
        """Raise a 401 `ApiError` unless `key` may write (`write`) or read."""
        if not self.keys or (not write and self.public_search):
            return
        if not self.is_valid(key):
            raise ApiError(401, "unauthorized",
                           "a valid API key is required (Authorization: Bearer <key>)"
                           if key is None else "invalid API key",
                           headers={"WWW-Authenticate": "Bearer"})


def _policy(request: Request) -> AccessPolicy:
    return request.app.state.access


def require_reader(request: Request,
                   credentials: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> None:
    """Dependency of the read and search endpoints."""
    _policy(request).check(credentials.credentials if credentials else None, write=False)


def require_writer(request: Request,
                   credentials: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> None:
    """Dependency of the endpoints that change the collection."""
    _policy(request).check(credentials.credentials if credentials else None, write=True)
