"""The runner's writes: handed to the database's writer thread, never run on the event loop.

    store = RunStore(db, on_stall=warn)
    rid = await store.write(lambda conn: runs.start_sequence(conn, ...))   # awaited
    store.write_later(lambda conn: events.add_event(conn, ...))           # queued, in order
    store.write_later(chunk_writer, samples=n)                            # raw data buffered
    await store.drain()                                                   # all committed

While another process holds the database's write lock the writes wait in the writer
thread's queue, in order, and the raw-data samples they carry stay in memory
(`buffered_samples`); the fixture heartbeat and the IMU reader go on. `on_stall(waited_s,
over)` is called on the event loop when a write has waited `WARN_AFTER_S`, every
`WARN_EVERY_S` after that, and once with `over=True` when the database is writable again.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import sqlite3
from collections.abc import Callable
from typing import Any, TypeVar

from station.store.db import Database

log = logging.getLogger(__name__)

T = TypeVar("T")

#: A write that waits this long is worth telling the operator about.
WARN_AFTER_S = 2.0
WARN_EVERY_S = 10.0

StallFn = Callable[[float, bool], None]


class RunStore:
    def __init__(self, db: Database, on_stall: StallFn | None = None) -> None:
        self.db = db
        self.on_stall = on_stall
        self.buffered_samples = 0
        self._pending: set[concurrent.futures.Future] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._warned_at: float | None = None  # the wait last reported, s

    @property
    def path(self) -> str:
        return self.db.path

    async def write(self, fn: Callable[[sqlite3.Connection], T]) -> T:
        """Run `fn(conn)` in a write transaction on the writer thread and wait for it."""
        return await asyncio.wrap_future(self._submit(fn, 0))

    def write_later(self, fn: Callable[[sqlite3.Connection], Any], *,
                    samples: int = 0) -> concurrent.futures.Future:
        """Queue `fn(conn)` without waiting; `samples` raw-data samples ride on it (held in
        memory until it commits). A failure is logged, and raised by `drain()`."""
        return self._submit(fn, samples)

    async def drain(self) -> None:
        """Wait until every write queued so far has committed (or failed: raised here)."""
        pending = list(self._pending)
        if pending:
            await asyncio.gather(*(asyncio.wrap_future(f) for f in pending))

    def _submit(self, fn: Callable[[sqlite3.Connection], Any],
                samples: int) -> concurrent.futures.Future:
        if self._loop is None:
            self._loop = asyncio.get_running_loop()
        fut = self.db.submit(fn, on_wait=self._waited_threadsafe)
        self.buffered_samples += samples
        self._pending.add(fut)
        fut.add_done_callback(lambda f: self._loop_call(self._done, f, samples))
        return fut

    def _loop_call(self, fn: Callable[..., None], *args: Any) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(fn, *args)
                return
            except RuntimeError:  # the loop is closing: account for it here
                pass
        fn(*args)

    def _done(self, fut: concurrent.futures.Future, samples: int) -> None:
        self._pending.discard(fut)
        self.buffered_samples -= samples
        if not fut.cancelled() and fut.exception() is not None:
            log.error("a database write failed: %s", fut.exception())
        if self._warned_at is not None and not self._pending_waiting():
            waited, self._warned_at = self._warned_at, None
            self._notify(waited, True)

    def _pending_waiting(self) -> bool:
        return any(f.running() for f in self._pending)

    def _waited_threadsafe(self, waited_s: float) -> None:
        self._loop_call(self._waited, waited_s)

    def _waited(self, waited_s: float) -> None:
        if waited_s < WARN_AFTER_S:
            return
        if self._warned_at is None or waited_s >= self._warned_at + WARN_EVERY_S:
            self._warned_at = waited_s
            self._notify(waited_s, False)

    def _notify(self, waited_s: float, over: bool) -> None:
        if self.on_stall is not None:
            try:
                self.on_stall(waited_s, over)
            except Exception:  # a warning must never take the run down
                log.exception("stall listener failed")
