"""Run events and their publication to subscribers (the web UI, the CLI progress display).

    bus = EventBus()
    async for event in bus.subscribe():     # from now on; ends when the bus closes
        print(event.kind, event.message)

`publish` never blocks and never raises: a subscriber that does not keep up loses the
oldest *progress* events first (they are superseded by later ones), never state changes,
faults or the outcome. Events worth keeping are also written to the events table by the
runner; the bus is for live display.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from dataclasses import asdict, dataclass, field
from typing import Any

from station.store.db import utcnow

#: Kinds: "state" (run state changes), "sequence" (tile state), "progress" (step text,
#: time left), "fixture", "imu", "fault", "outcome", "instruction" (operator must act).
PROGRESS_KINDS = ("progress",)


@dataclass(frozen=True)
class Event:
    kind: str
    message: str
    run_id: int | None = None
    level: str = "info"
    sample_index: int | None = None
    data: dict[str, Any] = field(default_factory=dict)
    ts: str = field(default_factory=utcnow)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


class _Subscriber:
    def __init__(self, maxsize: int) -> None:
        self.queue: asyncio.Queue[Event | None] = asyncio.Queue()
        self.maxsize = maxsize

    def put(self, event: Event | None) -> None:
        q = self.queue
        if event is not None and q.qsize() >= self.maxsize:
            # Drop one queued progress event to make room (never an important one).
            items = []
            while not q.empty():
                items.append(q.get_nowait())
            dropped = False
            for i, it in enumerate(items):
                if it is not None and it.kind in PROGRESS_KINDS:
                    del items[i]
                    dropped = True
                    break
            for it in items:
                q.put_nowait(it)
            if not dropped and event.kind in PROGRESS_KINDS:
                return
        q.put_nowait(event)


class EventBus:
    """Fan-out of events to any number of async subscribers (one event loop)."""

    def __init__(self, max_queue: int = 1000) -> None:
        self._subs: set[_Subscriber] = set()
        self._max = max_queue
        self._closed = False

    def publish(self, event: Event) -> None:
        for s in list(self._subs):
            s.put(event)

    async def subscribe(self) -> AsyncIterator[Event]:
        """Events published from now on, until `close()`; break out to unsubscribe."""
        sub = _Subscriber(self._max)
        self._subs.add(sub)
        try:
            while not self._closed or not sub.queue.empty():
                ev = await sub.queue.get()
                if ev is None:
                    return
                yield ev
        finally:
            self._subs.discard(sub)

    def close(self) -> None:
        self._closed = True
        for s in list(self._subs):
            s.put(None)
