"""/run/events: the operator panel pushed to the browser by server-sent events.

Each runner event makes the server render the panel partial from the station's snapshot
and send it as one `panel` event; static/station.js swaps it in. Events that arrive while
a frame is being rendered are coalesced into the next frame, and frames are at most
`MIN_FRAME_INTERVAL_S` apart, so a burst of runner events costs a few renders, not one
each, while a single event still reaches the browser at once.

Every panel keeps its stream open, the idle one too, so that a run started from another
screen appears on all of them, and so does its end. While the station is idle nothing is
sent (the operator may be typing a serial into the idle panel): the first frame goes out
when a run starts, and the last one shows the run's end. `live=1` says the page shows a
run in progress; then, and whenever the station is busy, the stream starts with a frame,
so a change between the page's rendering and the stream's start is not missed.

A stream lives no longer than its session: it ends (an `end` event, which makes the
browser close it) within `SESSION_CHECK_S` of a logout, of an admin disabling the user or
changing their password, and of the session's expiry.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import StreamingResponse

from app.middleware.auth import Operator
from app.pages.operator import _station
from app.presenters.panel import panel_view

router = APIRouter(include_in_schema=False)

MIN_FRAME_INTERVAL_S = 0.1
# A comment line this often keeps proxies and the browser from timing the stream out.
HEARTBEAT_S = 15.0
# How often an open stream checks that its session still holds: a logout, a disabled user,
# a changed password and an expired session end the stream within this time.
SESSION_CHECK_S = 0.5


def sse_frame(event: str, data: str, event_id: str = "") -> str:
    """One server-sent event. `event_id` (the SSE id, seen by the browser as lastEventId)
    is the time stamp of the oldest runner event the frame shows, so a client can measure
    how long an event took to reach it."""
    lines = "".join(f"data: {line}\n" for line in data.splitlines() or [""])
    head = f"id: {event_id}\n" if event_id else ""
    return f"{head}event: {event}\n{lines}\n"


@router.get("/run/events")
async def run_events(request: Request, user: Operator, live: bool = False) -> StreamingResponse:
    station = _station(request)
    templates = request.app.state.templates
    accounts, token = request.app.state.accounts, request.state.session_token

    def frame(event_id: str = "") -> tuple[str, bool]:
        panel = panel_view(station)
        html = templates.render_string(request, "_panel.html", {
            "panel": panel, "confirm_serial": "", "serial_value": "", "serial_error": "",
        })
        return sse_frame("panel", html, event_id), panel.active

    async def stream() -> AsyncIterator[str]:
        queue: asyncio.Queue[Any] = asyncio.Queue()

        async def pump() -> None:
            async for event in station.subscribe():
                queue.put_nowait(event)

        pump_task = asyncio.create_task(pump())
        try:
            active = live
            if live or station.busy:
                text, active = frame()
                yield text
            last = sent = checked = time.monotonic()
            while True:
                try:
                    first = await asyncio.wait_for(
                        queue.get(), max(0.0, checked + SESSION_CHECK_S - time.monotonic()))
                except TimeoutError:
                    first = None
                now = time.monotonic()
                if now - checked >= SESSION_CHECK_S:
                    if accounts.session_for(token) is None:
                        break  # logged out, disabled, password changed or expired
                    checked = now
                if first is None:
                    if pump_task.done():
                        break  # the station stopped
                    if now - sent >= HEARTBEAT_S:
                        sent = now
                        yield ": heartbeat\n\n"
                    continue
                if not (active or station.busy):
                    continue  # idle before and after: the panel has nothing new to show
                wait = MIN_FRAME_INTERVAL_S - (time.monotonic() - last)
                if wait > 0:
                    await asyncio.sleep(wait)
                while not queue.empty():
                    queue.get_nowait()
                text, active = frame(first.ts)
                last = sent = time.monotonic()
                yield text
            yield sse_frame("end", "")
        finally:
            pump_task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await pump_task

    return StreamingResponse(
        stream(),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"},
    )
