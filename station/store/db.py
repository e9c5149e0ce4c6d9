"""The station database: one serialised writer connection, separate reader connections.

    db = open_database("var/station.db")          # creates the file, applies migrations
    with db.write() as conn:                       # BEGIN IMMEDIATE ... COMMIT
        conn.execute("INSERT INTO units (serial, model) VALUES (?, ?)", ("SN-1", "X"))
    with db.read() as conn:                        # a read-only connection of its own
        rows = conn.execute("SELECT * FROM units").fetchall()

    await db.run_write(lambda conn: ...)           # from async code: the writer thread

`write()` blocks the calling thread: it is for synchronous callers (CLI commands, web
handlers that run in worker threads). Async code never writes on the event loop: it hands
the write to the writer thread (`submit` / `run_write`, station.store.writer), which waits
out another process's lock without stopping the loop. Both paths use the one writer
connection under one lock, so writes in this process are serialised; `BEGIN IMMEDIATE`
plus `busy_timeout` serialise them against other processes (a second station process,
`srt-station db upgrade`, a test). Reads are short and never blocked by a writer (WAL);
long reads (exports, history pages) belong in `await asyncio.to_thread(...)`.

Timestamps are ISO-8601 UTC text, millisecond precision, `Z` suffix (`utcnow`, the one form
of station.store.timestamps).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import os
import sqlite3
import stat
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

from station.store import migrate
from station.store.writer import PATIENCE_S, Abandon, WaitFn, WriterThread

T = TypeVar("T")

# Long enough for a writer in another process to finish a one-second raw chunk or a
# migration; short enough that a stuck process is reported instead of hanging the station.
BUSY_TIMEOUT_MS = 10_000


class SchemaError(Exception):
    """The database cannot be used by this software (too new, edited migration, bad file)."""


def readonly_uri(path: str) -> str:
    """A `file:` URI of `path` for a read-only connection; `as_uri` percent-escapes the
    characters a URI gives meaning to (`#`, `?`, `%`), which SQLite would otherwise take
    as the end of the file name (and then open or create another file)."""
    return Path(path).absolute().as_uri() + "?mode=ro"


#: The database, its WAL and its shared-memory file hold password hashes, sessions and the
#: audit log: readable by the station's own user only.
FILE_MODE = 0o600


def _create_private(path: str) -> None:
    """Create the database file 0600 if it does not exist yet; SQLite gives the -wal and
    -shm files the mode of the database file."""
    if path == ":memory:" or os.path.exists(path):
        return
    with contextlib.suppress(FileExistsError):
        os.close(os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, FILE_MODE))


def _restrict(path: str) -> None:
    """0600 for the database and its -wal/-shm, also when an older version of the station
    created them world-readable (only files this user owns: another's are left alone)."""
    if path == ":memory:":
        return
    for name in (path, path + "-wal", path + "-shm"):
        with contextlib.suppress(FileNotFoundError, PermissionError):
            st = os.stat(name)
            if st.st_uid == os.getuid() and stat.S_IMODE(st.st_mode) != FILE_MODE:
                os.chmod(name, FILE_MODE)


def _connect(path: str, *, readonly: bool) -> sqlite3.Connection:
    if readonly:
        conn = sqlite3.connect(
            readonly_uri(path), uri=True, isolation_level=None, check_same_thread=False
        )
    else:
        _create_private(path)
        conn = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
    conn.row_factory = sqlite3.Row
    conn.execute(f"PRAGMA busy_timeout = {BUSY_TIMEOUT_MS}")
    conn.execute("PRAGMA foreign_keys = ON")
    if not readonly:
        # WAL: readers never block the writer and see the last committed state.
        mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
        if mode.lower() != "wal" and path != ":memory:":
            conn.close()
            raise SchemaError(f"database {path}: cannot switch to WAL mode (got {mode!r})")
        # NORMAL in WAL mode: a committed transaction survives a process crash (SIGKILL);
        # only an OS crash or power loss may lose the last transactions, never corrupt.
        conn.execute("PRAGMA synchronous = NORMAL")
        _restrict(path)
    return conn


class Database:
    """One SQLite file: a locked writer connection and per-call reader connections.

    Use `open_database()` to get one with the schema up to date. Thread-safe.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = str(path)
        if self.path != ":memory:":
            parent = Path(self.path).parent
            if not parent.is_dir():
                raise SchemaError(
                    f"database {self.path}: directory {parent} does not exist; create it first"
                )
        try:
            self._writer = _connect(self.path, readonly=False)
        except sqlite3.DatabaseError as e:
            raise SchemaError(f"database {self.path}: {e}") from e
        self._lock = threading.RLock()
        self._depth = 0
        self._closed = False
        self._thread = WriterThread(self.path, self._write_once)

    # -- writes ---------------------------------------------------------------------

    @contextmanager
    def write(self) -> Iterator[sqlite3.Connection]:
        """A write transaction (`BEGIN IMMEDIATE`), committed on exit, rolled back on error.

        Nested use in the same thread joins the outer transaction (only the outermost
        commits). Blocks while another thread or process holds the write lock.
        """
        with self._transaction(BUSY_TIMEOUT_MS) as conn:
            yield conn

    def _write_once(self, fn: Callable[[sqlite3.Connection], T], busy_ms: int) -> T:
        """`fn(conn)` in one write transaction whose BEGIN waits at most `busy_ms` for
        another process's lock (the writer thread's single try)."""
        with self._transaction(busy_ms) as conn:
            return fn(conn)

    def submit(self, fn: Callable[[sqlite3.Connection], Any], *,
               patience_s: float = PATIENCE_S,
               on_wait: WaitFn | None = None,
               abandon: Abandon | None = None) -> concurrent.futures.Future:
        """Queue `fn(conn)` for the writer thread; never blocks (station.store.writer)."""
        return self._thread.submit(fn, patience_s=patience_s, on_wait=on_wait,
                                   abandon=abandon)

    async def run_write(self, fn: Callable[[sqlite3.Connection], T], *,
                        patience_s: float = PATIENCE_S, on_wait: WaitFn | None = None) -> T:
        """Await `fn(conn)` run by the writer thread: the event loop goes on meanwhile."""
        return await asyncio.wrap_future(self.submit(fn, patience_s=patience_s,
                                                     on_wait=on_wait))

    @contextmanager
    def _transaction(self, busy_ms: int) -> Iterator[sqlite3.Connection]:
        with self._lock:
            if self._closed:
                raise SchemaError(f"database {self.path} is closed")
            conn = self._writer
            if self._depth:
                self._depth += 1
                try:
                    yield conn
                finally:
                    self._depth -= 1
                return
            if busy_ms != BUSY_TIMEOUT_MS:
                conn.execute(f"PRAGMA busy_timeout = {int(busy_ms)}")
                try:
                    conn.execute("BEGIN IMMEDIATE")
                finally:
                    conn.execute(f"PRAGMA busy_timeout = {BUSY_TIMEOUT_MS}")
            else:
                conn.execute("BEGIN IMMEDIATE")
            self._depth = 1
            try:
                yield conn
            except BaseException:
                self._depth = 0
                if conn.in_transaction:
                    conn.execute("ROLLBACK")
                raise
            self._depth = 0
            conn.execute("COMMIT")

    def execute(self, sql: str, params: tuple | dict = ()) -> int:
        """One write statement in its own transaction; returns `lastrowid`."""
        with self.write() as conn:
            cur = conn.execute(sql, params)
            return int(cur.lastrowid or 0)

    # -- reads ----------------------------------------------------------------------

    @contextmanager
    def read(self) -> Iterator[sqlite3.Connection]:
        """A fresh read-only connection (rows are `sqlite3.Row`), closed on exit.

        Statements run in autocommit; wrap several in `BEGIN` ... `COMMIT` for one
        consistent snapshot. Never blocked by the writer (WAL).
        """
        if self.path == ":memory:":
            # A private in-memory database exists only on the writer connection.
            with self._lock:
                yield self._writer
            return
        conn = _connect(self.path, readonly=True)
        try:
            yield conn
        finally:
            conn.close()

    def query(self, sql: str, params: tuple | dict = ()) -> list[sqlite3.Row]:
        with self.read() as conn:
            return conn.execute(sql, params).fetchall()

    def query_one(self, sql: str, params: tuple | dict = ()) -> sqlite3.Row | None:
        with self.read() as conn:
            return conn.execute(sql, params).fetchone()

    # -- schema ---------------------------------------------------------------------

    def migrate(self, migrations_dir: Path | None = None) -> list[int]:
        """Apply pending migrations (see `station.store.migrate`); returns versions applied."""
        with self._lock:
            try:
                return migrate.apply(self._writer, migrations_dir)
            except migrate.MigrationError as e:
                raise SchemaError(f"database {self.path}: {e}") from e

    def schema_version(self) -> int:
        with self._lock:
            return int(self._writer.execute("PRAGMA user_version").fetchone()[0])

    def integrity_check(self) -> str:
        """`PRAGMA integrity_check`: "ok" or the first problem found."""
        with self._lock:
            return str(self._writer.execute("PRAGMA integrity_check").fetchone()[0])

    def vacuum(self) -> None:
        """Give free pages back to the file system: VACUUM (a copy of the database is
        written, so it needs as much free space again) with auto_vacuum set to
        incremental, then the WAL truncated. Holds the write lock while it runs."""
        with self._lock:
            self._writer.execute("PRAGMA auto_vacuum = INCREMENTAL")
            self._writer.execute("VACUUM")
            self._writer.execute("PRAGMA wal_checkpoint(TRUNCATE)")

    def close(self) -> None:
        """Finish the writes already queued for the writer thread, then close."""
        self._thread.close()
        with self._lock:
            if not self._closed:
                self._closed = True
                self._writer.close()

    def __enter__(self) -> Database:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_database(
    path: str | Path, *, upgrade: bool = True, migrations_dir: Path | None = None
) -> Database:
    """Open (creating if needed) the database at `path` and bring its schema up to date.

    With `upgrade=False` the schema is only checked: a database behind the code raises
    `SchemaError` naming `srt-station db upgrade`. A database newer than the code always
    raises `SchemaError` (never touched), as does a migration edited after it was applied.
    """
    db = Database(path)
    try:
        if upgrade:
            db.migrate(migrations_dir)
        else:
            with db._lock:
                state = migrate.status(db._writer, migrations_dir)
            if state.newer_than_code:
                raise SchemaError(f"database {db.path}: {state.describe()}")
            if state.pending:
                raise SchemaError(
                    f"database {db.path} is at schema version {state.current}, the software "
                    f"needs {state.latest}: run `srt-station db upgrade --db {db.path}`"
                )
    except BaseException:
        db.close()
        raise
    return db
