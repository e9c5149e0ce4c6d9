"""The writer thread: every write of async code runs here, so the event loop never waits.

    fut = db.submit(lambda conn: runs.finish_run(conn, ...))    # concurrent.futures.Future
    await db.run_write(fn)                                      # the same, from async code

One thread owns the writing (as Datasette's `execute_write_fn`): jobs run one after the
other in the order they were submitted, each in its own `BEGIN IMMEDIATE` transaction on
the database's one writer connection, under the same lock as the blocking `db.write()`
of synchronous callers (CLI commands, web handlers in worker threads), so both paths stay
serialised in this process and against other processes.

A write that finds the database locked by another process (a backup, `sqlite3` held open
in a shell, a second station) or its disk full (SQLITE_FULL, ENOSPC, a quota) is retried,
with the job's place in the queue kept, until it succeeds, its patience runs out
(`DatabaseBusy`, `DiskFull`) or its submitter gives up on it (`Abandon`). A write that
failed is never dropped while later ones go on. The job's `on_wait(seconds, error)` is
called from this thread after each failed try: the runner turns it into a warning event.
Jobs queued behind wait their turn, so a sequence result is never committed before the
raw data submitted before it.
"""

from __future__ import annotations

import concurrent.futures
import errno
import logging
import queue
import sqlite3
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from station.store import disk

log = logging.getLogger(__name__)

#: How long one try waits for another process's lock (SQLite's busy timeout on the try).
TRY_TIMEOUT_MS = 1_000
#: Default patience of a job: longer than any lock a healthy station sees, short enough
#: that a database locked for good is reported instead of hanging the station.
PATIENCE_S = 300.0

WaitFn = Callable[[float, BaseException], None]
#: The database's single try: `write_once(fn, busy_ms)` runs fn(conn) in one transaction.
WriteOnce = Callable[[Callable[[sqlite3.Connection], Any], int], Any]


class DatabaseBusy(sqlite3.OperationalError):
    """Another process has held the database's write lock for longer than a job's patience."""


class DiskFull(sqlite3.OperationalError):
    """The database's disk has stayed full for longer than a job's patience."""


class Abandon:
    """A submitter's way to give up on its jobs still waiting: `give_up(error)` fails each
    of them with `error` when the writer reaches it (or at its next try)."""

    def __init__(self) -> None:
        self.error: BaseException | None = None

    def give_up(self, error: BaseException) -> None:
        self.error = error


def is_busy(e: BaseException) -> bool:
    """Whether an SQLite error means "locked by another connection, try again"."""
    if not isinstance(e, sqlite3.OperationalError) or isinstance(e, DatabaseBusy):
        return False
    code = getattr(e, "sqlite_errorcode", None)
    if code is not None:
        return code & 0xFF in (sqlite3.SQLITE_BUSY, sqlite3.SQLITE_LOCKED)
    return "locked" in str(e) or "busy" in str(e)


def is_disk_full(e: BaseException) -> bool:
    """Whether an error means "the disk (or the user's quota) is full"."""
    if isinstance(e, DiskFull):
        return False
    if isinstance(e, OSError):
        return e.errno in (errno.ENOSPC, errno.EDQUOT)
    if not isinstance(e, sqlite3.DatabaseError):
        return False
    code = getattr(e, "sqlite_errorcode", None)
    if code is not None and code & 0xFF == sqlite3.SQLITE_FULL:
        return True
    return "disk is full" in str(e)


@dataclass
class _Job:
    fn: Callable[[sqlite3.Connection], Any]
    future: concurrent.futures.Future
    patience_s: float
    on_wait: WaitFn | None
    abandon: Abandon | None


class WriterThread:
    """The queue of write jobs of one database and the thread that runs them."""

    def __init__(self, path: str, write_once: WriteOnce) -> None:
        self.path = path
        self._write_once = write_once
        self._queue: queue.SimpleQueue[_Job | None] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._start_lock = threading.Lock()
        self._closed = False

    def submit(self, fn: Callable[[sqlite3.Connection], Any], *,
               patience_s: float = PATIENCE_S,
               on_wait: WaitFn | None = None,
               abandon: Abandon | None = None) -> concurrent.futures.Future:
        if self._closed:
            raise RuntimeError(f"database {self.path} is closed")
        fut: concurrent.futures.Future = concurrent.futures.Future()
        self._start()
        self._queue.put(_Job(fn, fut, patience_s, on_wait, abandon))
        return fut

    def _start(self) -> None:
        with self._start_lock:
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, daemon=True,
                                                name=f"sqlite writer {self.path}")
                self._thread.start()

    def _run(self) -> None:
        while True:
            job = self._queue.get()
            if job is None:
                return
            if job.future.set_running_or_notify_cancel():
                self._execute(job)

    def _execute(self, job: _Job) -> None:
        started = time.monotonic()
        while True:
            if job.abandon is not None and job.abandon.error is not None:
                job.future.set_exception(job.abandon.error)
                return
            try:
                result = self._write_once(job.fn, TRY_TIMEOUT_MS)
            except BaseException as e:  # handed to the waiting caller
                if not (is_busy(e) or is_disk_full(e)):
                    job.future.set_exception(e)
                    return
                waited = time.monotonic() - started
                if job.on_wait is not None:
                    try:
                        job.on_wait(waited, e)
                    except Exception:  # a listener must not stop the writer
                        log.exception("on_wait listener failed")
                if waited >= job.patience_s:
                    job.future.set_exception(self._gave_up(e, waited))
                    return
                time.sleep(0.05 if is_busy(e) else 0.25)
                continue
            job.future.set_result(result)
            return

    def _gave_up(self, e: BaseException, waited: float) -> sqlite3.OperationalError:
        if is_disk_full(e):
            return DiskFull(
                f"database {self.path} cannot be written: {disk.describe(self.path)} has "
                f"been full for {waited:.0f} s ({e}); free space on it")
        return DatabaseBusy(
            f"database {self.path} has been locked by another process for "
            f"{waited:.0f} s: find the program holding it (a backup, an open "
            "sqlite3 shell, a second station) and close it")

    def close(self) -> None:
        """Run the jobs already queued, then stop the thread."""
        self._closed = True
        with self._start_lock:
            thread = self._thread
        if thread is not None:
            self._queue.put(None)
            thread.join()
