"""Slow clients time out: a request's headers and body must arrive within a bound.

uvicorn bounds an idle keep-alive connection (`timeout_keep_alive`) and the size of
incomplete headers (h11's limit), but not the time a client takes to send them: a client
that sends one header byte every few seconds, or a body that never ends, held its
connection (and a slot of the server) open for as long as it liked. `timed_http(s)` is
uvicorn's HTTP protocol (`http=` of uvicorn.Config) with a deadline: from the moment a
connection opens, or the first byte of a next request on a kept-alive one, the request's
headers and body must be complete within `s` seconds, else the connection is closed (with
408 Request Timeout when the headers never completed). The response then takes as long
as it takes: an event stream is not cut.

Both the station (`[web] request_timeout_s`) and the fleet (`fleet serve
--request-timeout`) serve through it.
"""

from __future__ import annotations

import asyncio
import functools
import logging
from typing import Any

from uvicorn.protocols.http.auto import AutoHTTPProtocol

_log = logging.getLogger("uvicorn.error")
_REQUEST_TIMEOUT = (b"HTTP/1.1 408 Request Timeout\r\ncontent-type: text/plain; charset=utf-8\r\n"
                    b"content-length: 43\r\nconnection: close\r\n\r\n"
                    b"The request was not sent completely in time")


class _TimedHTTP(AutoHTTPProtocol):  # type: ignore[misc, valid-type]
    """uvicorn's protocol (h11 or httptools: both keep the current request in `cycle`, its
    `more_body` False once the body is complete) with the read deadline."""

    def __init__(self, *args: Any, request_timeout_s: float, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._timeout_s = request_timeout_s
        self._deadline: asyncio.TimerHandle | None = None
        self._previous: object | None = None  # the cycle before the request being read

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm()

    def data_received(self, data: bytes) -> None:
        if self._deadline is None:
            self._arm()  # the first bytes of the next request on a kept-alive connection
        super().data_received(data)
        cycle = self.cycle
        if cycle is not None and cycle is not self._previous and not cycle.more_body:
            self._disarm()  # headers and body are in

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)

    def _arm(self) -> None:
        self._previous = self.cycle
        self._deadline = self.loop.call_later(self._timeout_s, self._expired)

    def _disarm(self) -> None:
        if self._deadline is not None:
            self._deadline.cancel()
            self._deadline = None

    def _expired(self) -> None:
        self._deadline = None
        if self.transport.is_closing():
            return
        headers_done = self.cycle is not None and self.cycle is not self._previous
        _log.info("%s: the request's %s did not arrive within %g s: connection closed",
                  self.client, "body" if headers_done else "headers", self._timeout_s)
        if not headers_done:
            self.transport.write(_REQUEST_TIMEOUT)
        self.transport.close()


def timed_http(request_timeout_s: float) -> Any:
    """The `http=` protocol of uvicorn.Config that drops requests slower than
    `request_timeout_s` to arrive (a partial of a module-level class: it can be pickled
    to uvicorn's worker processes)."""
    if not request_timeout_s > 0:
        raise ValueError(f"request_timeout_s must be positive, got {request_timeout_s}")
    return functools.partial(_TimedHTTP, request_timeout_s=request_timeout_s)
