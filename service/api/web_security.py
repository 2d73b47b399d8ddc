"""What browsers may do with the service's responses: the headers that say it.

Every response carries `X-Content-Type-Options: nosniff` (a JSON error or an uploaded
thumbnail is never run as a script or a page) and `Referrer-Policy: no-referrer` (image ids
in URLs never leak to other sites). The HTML pages (the web page at `/`, the API
documentation at `/docs`) also carry a `Content-Security-Policy` that allows their own
inline scripts and styles by hash (CSP level 2), requests and images of their own origin,
and nothing else: no other site's script, no framing.
"""

from __future__ import annotations

import base64
import hashlib
import re

from starlette.datastructures import MutableHeaders
from starlette.types import Message, Receive, Scope, Send

from viewfinder.service.api.asgi import HttpMiddleware

#: Headers every response carries.
COMMON_HEADERS = {"X-Content-Type-Options": "nosniff", "Referrer-Policy": "no-referrer"}

_INLINE = {kind: re.compile(rf"<{kind}>(.*?)</{kind}>", re.DOTALL) for kind in ("script", "style")}


def _hashes(html: str, kind: str) -> list[str]:
    """`'sha256-…'` sources of the inline `<script>` or `<style>` elements of `html`."""
    return [
        f"'sha256-{base64.b64encode(hashlib.sha256(body.encode()).digest()).decode()}'"
        for body in _INLINE[kind].findall(html)
    ]


def content_security_policy(
    html: str, scripts: tuple[str, ...] = (), styles: tuple[str, ...] = ()
) -> str:
    """The policy of one HTML page: its inline scripts and styles (by hash) and the extra
    `scripts`/`styles` sources (`'self'`, `'unsafe-inline'`…), data and blob images,
    fetches to its own origin."""
    # A hash makes browsers ignore 'unsafe-inline': give only one of them.
    script_src = (
        " ".join([*scripts, *([] if "'unsafe-inline'" in scripts else _hashes(html, "script"))])
        or "'none'"
    )
    style_src = (
        " ".join([*styles, *([] if "'unsafe-inline'" in styles else _hashes(html, "style"))])
        or "'none'"
    )
    return "; ".join(
        [
            "default-src 'none'",
            f"script-src {script_src}",
            f"style-src {style_src}",
            "img-src 'self' data: blob:",
            "connect-src 'self'",
            "base-uri 'none'",
            "form-action 'none'",
            "frame-ancestors 'none'",
        ]
    )


def page_headers(
    html: str, scripts: tuple[str, ...] = (), styles: tuple[str, ...] = ()
) -> dict[str, str]:
    """Headers of an HTML page: its `Content-Security-Policy` (`content_security_policy`)."""
    return {
        "Content-Security-Policy": content_security_policy(html, scripts, styles),
        "Cache-Control": "no-cache",
    }


class SecurityHeadersMiddleware(HttpMiddleware):
    """ASGI middleware adding `COMMON_HEADERS` to every HTTP response."""

    async def handle(self, scope: Scope, receive: Receive, send: Send) -> None:

        async def with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = MutableHeaders(scope=message)
                for name, value in COMMON_HEADERS.items():
                    headers.setdefault(name, value)
            await send(message)

        await self.app(scope, receive, with_headers)
