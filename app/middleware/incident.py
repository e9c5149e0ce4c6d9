"""Unexpected errors: a reference id for the person who saw it, the details in the log.

Error pages and API problems never show an exception's type or message (they can carry
paths, SQL or data); they show a short reference, and the log line with the traceback
carries the same reference, so the engineer finds it from what the operator reads out.
"""

from __future__ import annotations

import logging
import secrets
from collections.abc import Callable

from starlette.requests import Request
from starlette.responses import Response
from starlette.types import ASGIApp, Message, Receive, Scope, Send

log = logging.getLogger("app.incident")


def log_incident(method: str, path: str, exc: BaseException) -> str:
    """Log `exc` with its traceback under a new reference id; returns the id."""
    reference = "E-" + secrets.token_hex(4).upper()
    log.error("unexpected error, reference %s, in %s %s", reference, method, path,
              exc_info=(type(exc), exc, exc.__traceback__))
    return reference


class UnexpectedErrors:
    """ASGI middleware: an exception no handler took becomes a 500 answer with a reference
    (rendered by `render(request, reference)`), logged once with its traceback.

    A middleware rather than an `Exception` handler, which Starlette runs outside every
    middleware: the 500 page would miss the security and no-store headers.
    """

    def __init__(self, app: ASGIApp, *, render: Callable[[Request, str], Response]) -> None:
        self.app = app
        self.render = render

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def watched_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, watched_send)
        except Exception as exc:
            if started:
                raise  # the answer is under way: nothing to replace it with
            request = Request(scope, receive)
            reference = log_incident(request.method, request.url.path, exc)
            await self.render(request, reference)(scope, receive, send)
