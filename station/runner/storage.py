"""The runner's writes: handed to the database's writer thread, never run on the event loop.

    store = RunStore(db, on_stall=warn)
    rid = await store.write(lambda conn: runs.start_sequence(conn, ...))   # awaited
    store.write_later(lambda conn: events.add_event(conn, ...))           # queued, in order
    store.write_later(chunk_writer, samples=n)                            # raw data buffered
    await store.drain()                                                   # all committed

While another process holds the database's write lock, or its disk is full, the writes
wait in the writer thread's queue, in order, and the raw-data samples they carry stay in
memory (`buffered_samples`); the fixture heartbeat and the IMU reader go on. `on_stall(
waited_s, over)` is called on the event loop when a write has waited `WARN_AFTER_S`, every
`WARN_EVERY_S` after that, and once with `over=True` when the database is writable again;
`stall_error` is what the last try met (a lock or a full disk: `is_disk_full`).

A queued write that fails is never dropped while the run goes on: the store gives up on
every write queued after it (`abandon`) and keeps the failure in `error`, which the
recorder raises to the runner. `abandon(error)` is also how the recorder stops waiting
when the buffer would overflow; writes submitted afterwards (the run's ending) get one
try each.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import sqlite3
from collections.abc import Callable
from typing import Any, TypeVar

from station.store.db import Database
from station.store.writer import Abandon

log = logging.getLogger(__name__)

T = TypeVar("T")

#: A write that waits this long is worth telling the operator about.
WARN_AFTER_S = 2.0
WARN_EVERY_S = 10.0

StallFn = Callable[[float, bool], None]


class StorageFailed(Exception):
    """The run's writes cannot be stored (a failed write, or raw data that no longer fit
    in memory while the database waits): the run must stop rather than lose data."""


class RunStore:
    def __init__(self, db: Database, on_stall: StallFn | None = None) -> None:
        self.db = db
        self.on_stall = on_stall
        self.buffered_samples = 0
        self._pending: set[concurrent.futures.Future] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._warned_at: float | None = None  # the wait last reported, s
        #: What the last waiting try met (another process's lock, a full disk); None
        #: again once a write of this store has committed.
        self.stall_error: BaseException | None = None
        #: Why the store gave up on its queued writes (StorageFailed), None while it has not.
        self.error: StorageFailed | None = None
        self._abandon = Abandon()

    @property
    def path(self) -> str:
        return self.db.path

    async def write(self, fn: Callable[[sqlite3.Connection], T]) -> T:
        """Run `fn(conn)` in a write transaction on the writer thread and wait for it."""
        return await asyncio.wrap_future(self._submit(fn, 0, later=False))

    def write_later(self, fn: Callable[[sqlite3.Connection], Any], *,
                    samples: int = 0) -> concurrent.futures.Future:
        """Queue `fn(conn)` without waiting; `samples` raw-data samples ride on it (held in
        memory until it commits). A failure is logged, and raised by `drain()`."""
        return self._submit(fn, samples, later=True)

    def abandon(self, error: StorageFailed) -> None:
        """Fail every write queued so far with `error`; later writes get one try each."""
        if self.error is None:
            self.error = error
        self._abandon.give_up(error)
        self._abandon = Abandon()

    async def drain(self) -> None:
        """Wait until every write queued so far has committed (or failed: raised here,
        unless the store has given up for `error`, which the run reports)."""
        pending = list(self._pending)
        if pending:
            done = await asyncio.gather(*(asyncio.wrap_future(f) for f in pending),
                                        return_exceptions=True)
            failed = [r for r in done if isinstance(r, BaseException)]
            if failed and self.error is None:  # else the run already stops for `error`
                raise failed[0]

    def _submit(self, fn: Callable[[sqlite3.Connection], Any], samples: int, *,
                later: bool) -> concurrent.futures.Future:
        if self._loop is None:
            self._loop = asyncio.get_running_loop()
        kw = {} if self.error is None else {"patience_s": 0.0}
        fut = self.db.submit(fn, on_wait=self._waited_threadsafe, abandon=self._abandon, **kw)
        self.buffered_samples += samples
        self._pending.add(fut)
        fut.add_done_callback(lambda f: self._loop_call(self._done, f, samples, later))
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

    def _done(self, fut: concurrent.futures.Future, samples: int, later: bool) -> None:
        self._pending.discard(fut)
        self.buffered_samples -= samples
        e = None if fut.cancelled() else fut.exception()
        if e is None:  # the writer got through: nothing of this store waits any more
            self.stall_error = None
        if e is not None and not isinstance(e, StorageFailed):
            log.error("a database write failed: %s", e)
            if later and self.error is None:
                self.abandon(StorageFailed(
                    f"a write to the database {self.db.path} failed: {e}; the writes queued "
                    "after it are not stored (the run stops so that no data are lost)"))
        if self._warned_at is not None and not self._pending_waiting():
            waited, self._warned_at = self._warned_at, None
            self._notify(waited, True)

    def _pending_waiting(self) -> bool:
        return any(f.running() for f in self._pending)

    def _waited_threadsafe(self, waited_s: float, error: BaseException) -> None:
        self.stall_error = error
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
