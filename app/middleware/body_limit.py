"""Request bodies are bounded before anything reads them: routing, login checks, forms.

An ASGI middleware in front of the whole app. A request whose Content-Length is above the
limit of its path is answered 413 at once, without reading a byte of its body; a body
without Content-Length (chunked) is counted as it arrives and refused as soon as it
passes the limit. So an anonymous client cannot make the station read, parse or spool to
a temporary file more than the limit (Starlette's form parser keeps parts below 1 MiB in
memory, so below the limit nothing reaches the disk either).

The limits are small: every form of the station is a few fields. `limits` raises the
limit for path prefixes that need more (a pasted product profile).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

from starlette.requests import Request
from starlette.responses import Response
from starlette.types import ASGIApp, Message, Receive, Scope, Send

DEFAULT_LIMIT = 64 * 1024

#: Renders the refusal: (request, status, title, message) -> response (HTML or problem).
Refusal = Callable[[Request, int, str, str], Response]


class BodyTooLarge(Exception):
    """Raised into the app from `receive` when a counted body passes the limit."""


def describe(n: int) -> str:
    if n >= 1024 * 1024:
        return f"{n / (1024 * 1024):.1f} MiB"
    if n >= 1024:
        return f"{n / 1024:.0f} KiB"
    return f"{n} bytes"


class BodyLimit:
    def __init__(
        self,
        app: ASGIApp,
        *,
        render: Refusal,
        default_limit: int = DEFAULT_LIMIT,
        limits: Mapping[str, int] | None = None,
    ) -> None:
        self.app = app
        self.render = render
        self.default_limit = default_limit
        # Longest prefix first, so "/admin/profiles" wins over "/admin".
        self.limits = sorted((limits or {}).items(), key=lambda kv: -len(kv[0]))

    def limit_for(self, path: str) -> int:
        for prefix, limit in self.limits:
            if path == prefix or path.startswith(prefix.rstrip("/") + "/"):
                return limit
        return self.default_limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.limit_for(scope["path"])
        declared = _content_length(scope)
        if declared == -1:
            await self._refuse(scope, send, 400, "Invalid request",
                               "The request's Content-Length header is not a number.")
            return
        if declared is not None and declared > limit:
            await self._refuse_size(scope, send, limit, describe(declared))
            return

        received = 0
        exceeded = False
        started = False

        async def counted_receive() -> Message:
            nonlocal received, exceeded
            if exceeded:
                raise BodyTooLarge
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    exceeded = True
                    raise BodyTooLarge
            return message

        async def guarded_send(message: Message) -> None:
            nonlocal started
            # Once the body was refused, whatever the app answers (often a "could not
            # parse the body" error) is replaced by the 413 below.
            if exceeded and not started:
                return
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, counted_receive, guarded_send)
        except BodyTooLarge:
            if started:
                raise
        if exceeded and not started:
            await self._refuse_size(scope, send, limit, f"more than {describe(limit)}")

    async def _refuse_size(self, scope: Scope, send: Send, limit: int, size: str) -> None:
        await self._refuse(
            scope, send, 413, "Request too large",
            f"The request body is {size}; this station accepts at most {describe(limit)} "
            f"for {scope['path']}. Nothing was stored.",
        )

    async def _refuse(self, scope: Scope, send: Send, status: int, title: str,
                      message: str) -> None:
        async def no_body() -> Message:
            return {"type": "http.disconnect"}

        response = self.render(Request(scope, no_body), status, title, message)
        # The unread body is not drained: the connection closes after the answer.
        response.headers["Connection"] = "close"
        await response(scope, no_body, send)


def _content_length(scope: Scope) -> int | None:
    """The declared body length; None when absent; -1 when not a number."""
    for key, value in scope.get("headers", ()):
        if key == b"content-length":
            text = value.decode("latin-1").strip()
            return int(text) if text.isdigit() else -1
    return None
