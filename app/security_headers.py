"""Response headers that make the pages harder to misuse: no framing, no MIME sniffing,
scripts only from the station itself (everything is vendored, so nothing else is needed).

A plain ASGI middleware rather than Starlette's BaseHTTPMiddleware, which would buffer
the server-sent event stream of the operator panel.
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


class SecurityHeaders:
    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        is_api = scope["path"].startswith("/api/")

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                present = {k.lower() for k, _ in headers}
                for k, v in HEADERS:
                    if k not in present:
                        headers.append((k, v))
                if not is_api and b"content-security-policy" not in present:
                    headers.append((b"content-security-policy", CSP.encode()))
                message["headers"] = headers
            await send(message)

        await self.app(scope, receive, send_with_headers)
