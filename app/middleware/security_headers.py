"""Response headers that make the pages harder to misuse: no framing, no MIME sniffing,
scripts only from the station itself (everything is vendored, so nothing else is needed),
no caching of pages (they show who is logged in, results, and once an API token's secret),
and HSTS when the station is served over TLS.

Set here for every response by construction, so a new page cannot forget them. A plain
ASGI middleware rather than Starlette's BaseHTTPMiddleware, which would buffer the
server-sent event stream of the operator panel.
"""

from __future__ import annotations

from starlette.types import ASGIApp, Message, Receive, Scope, Send

# Styles: uPlot and htmx set element styles from script; 'unsafe-inline' covers the
# style attributes in markup too. Scripts: only files from /static (JSON data blocks are
# not executed, so they need no allowance).
CSP = ("default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; "
       "img-src 'self' data:; connect-src 'self'; frame-ancestors 'none'; base-uri 'self'; "
       "form-action 'self'")

HEADERS = [
    (b"x-content-type-options", b"nosniff"),
    (b"x-frame-options", b"DENY"),
    (b"referrer-policy", b"same-origin"),
]
API_CACHE = b"private, no-cache"
# One year; no includeSubDomains: the station does not own its host's parent domain.
HSTS = (b"strict-transport-security", b"max-age=31536000")


class SecurityHeaders:
    """`hsts`: send Strict-Transport-Security ([web] behind_tls)."""

    def __init__(self, app: ASGIApp, *, hsts: bool = False) -> None:
        self.app = app
        self.hsts = hsts

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        path = scope["path"]
        is_api = path.startswith("/api/")
        is_static = path.startswith("/static/")

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                present = {k.lower() for k, _ in headers}
                for k, v in HEADERS:
                    if k not in present:
                        headers.append((k, v))
                if not is_api and b"content-security-policy" not in present:
                    headers.append((b"content-security-policy", CSP.encode()))
                # Pages (and their errors and redirects) are never stored by the browser or
                # a proxy; the vendored static files may be. API answers may be kept by the
                # client itself only, and revalidated (a run record's ETag).
                if not is_static and b"cache-control" not in present:
                    headers.append((b"cache-control", API_CACHE if is_api else b"no-store"))
                if self.hsts and HSTS[0] not in present:
                    headers.append(HSTS)
                message["headers"] = headers
            await send(message)

        await self.app(scope, receive, send_with_headers)
