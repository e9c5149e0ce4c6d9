"""Online backup of the station database, and its restore onto a stopped station.

    result = backup("var/station.db", "backup/station-2026-12-22.db")   # station running
    result = restore("backup/station-2026-12-22.db", "var/station.db")  # station stopped

Backup: SQLite's backup API copies the pages in steps of `STEP_PAGES` from a read-only
connection that holds one read transaction for the whole copy. In WAL mode a reader never
blocks the writer, so the station's writer thread goes on committing raw chunks while the
copy is made; the held snapshot means the steps never restart when it does (a step-wise
backup without it starts again after every write by another connection), and the copy is
the database as it was at the snapshot. Before it says done the copy is checked:
`PRAGMA integrity_check`, the number of runs equal to the snapshot's, and the SHA-256 of
the newest ended run's recording (the bytes of the download) equal to the snapshot's.
It is written to `FILE.partial` and renamed only then, as one self-contained file
(rollback-journal mode, no -wal beside it); the file is private (0600: it holds password
hashes and sessions like the database).

Restore: refused while any process has the database open (`holders`: an open SQLite
connection in WAL mode holds a shared lock on the dead-man-switch byte of the -shm file,
so an exclusive lock on it fails; the station, `srt-station serve` or a calibration,
keeps the database open as long as it runs). The file is checked as above, the current
database (checkpointed) is kept beside it as `DB.replaced-<time>`, the copy is put in
place and checked again.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
import sqlite3
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from station.recording import recording_to_bytes
from station.store.db import FILE_MODE, readonly_uri
from station.store.stored_run import StoredRunError, stored_run

#: Pages per backup step (4 KiB pages: 4 MiB); the copy sleeps STEP_SLEEP_S between steps
#: so that it takes a share of the disk, not all of it.
STEP_PAGES = 1024
STEP_SLEEP_S = 0.001
#: The byte of a WAL database's -shm file every open connection holds a shared lock on
#: (SQLite's os_unix.c: UNIX_SHM_DMS, the "dead man switch").
_SHM_DMS_BYTE = 128


class BackupError(Exception):
    """A backup or restore could not be made or did not check out; the message says why."""


@dataclass(frozen=True)
class Check:
    """What a copy was checked against: its integrity, its runs, one recording's digest."""

    integrity: str
    runs: int
    run_id: int | None  # the run whose recording was compared (None: no run has one)
    sha256: str | None

    def as_dict(self) -> dict[str, object]:
        return {"integrity": self.integrity, "runs": self.runs,
                "recording_run_id": self.run_id, "recording_sha256": self.sha256}


@dataclass(frozen=True)
class Result:
    path: str
    bytes: int
    seconds: float
    check: Check
    replaced: str | None = None  # restore: where the database it replaced was kept


def backup(db_path: str | Path, out: str | Path, *,
           on_progress: Callable[[int, int], None] | None = None) -> Result:
    """Copy the database at `db_path` to `out` while the station runs, then check it."""
    db_path, out = Path(db_path), Path(out)
    if not db_path.exists():
        raise BackupError(f"database {db_path} does not exist")
    if out.resolve() == db_path.resolve():
        raise BackupError(f"{out} is the database itself: name another file")
    if not out.parent.is_dir():
        raise BackupError(f"folder {out.parent} does not exist: create it first")
    partial = out.with_name(out.name + ".partial")
    partial.unlink(missing_ok=True)
    started = time.monotonic()
    src = sqlite3.connect(readonly_uri(str(db_path)), uri=True, isolation_level=None)
    src.row_factory = sqlite3.Row
    try:
        src.execute("BEGIN")  # one snapshot for the copy and for what it is checked against
        expected = _facts(src)
        _create_private(partial)
        dst = sqlite3.connect(partial)
        try:
            src.backup(dst, pages=STEP_PAGES, sleep=STEP_SLEEP_S,
                       progress=None if on_progress is None else
                       (lambda _status, remaining, total: on_progress(total - remaining, total)))
            # One self-contained file (no -wal beside it); the station sets WAL again when
            # it opens a restored copy.
            dst.execute("PRAGMA journal_mode = DELETE")
        finally:
            dst.close()
        src.execute("COMMIT")
    except sqlite3.Error as e:
        partial.unlink(missing_ok=True)
        raise BackupError(f"backup of {db_path} to {out} failed: {e}") from e
    finally:
        src.close()
    try:
        got = check_file(partial, expected)
    except BackupError:
        partial.unlink(missing_ok=True)
        raise
    os.replace(partial, out)
    return Result(str(out), out.stat().st_size, time.monotonic() - started, got)


def restore(backup_file: str | Path, db_path: str | Path) -> Result:
    """Put `backup_file` in place of the database at `db_path` (station stopped)."""
    backup_file, db_path = Path(backup_file), Path(db_path)
    started = time.monotonic()
    if not backup_file.is_file():
        raise BackupError(f"backup file {backup_file} does not exist")
    if db_path.exists() and holders(db_path):
        raise BackupError(
            f"database {db_path} is open in another process (the station, a calibration or "
            "an sqlite3 shell): stop it first (e.g. `systemctl stop srt-station`), then restore")
    expected = check_file(backup_file, None)
    staged = db_path.with_name(db_path.name + ".restoring")
    staged.unlink(missing_ok=True)
    _copy_file(backup_file, staged)
    check_file(staged, expected)
    replaced = None
    if db_path.exists():
        # The old database with its WAL folded in, kept under a new name: nothing is lost.
        old = sqlite3.connect(db_path, isolation_level=None)
        try:
            old.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        finally:
            old.close()
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
        replaced = str(db_path.with_name(f"{db_path.name}.replaced-{stamp}"))
        os.replace(db_path, replaced)
    for leftover in (Path(f"{db_path}-wal"), Path(f"{db_path}-shm")):
        leftover.unlink(missing_ok=True)  # they belonged to the database just moved away
    os.replace(staged, db_path)
    got = check_file(db_path, expected)
    return Result(str(db_path), db_path.stat().st_size, time.monotonic() - started, got,
                  replaced)


def check_file(path: Path, expected: Check | None) -> Check:
    """Check the database file at `path`; with `expected`, also that it holds the same runs
    and the same recording digest. Raises BackupError naming what differs."""
    try:
        # immutable: a file nobody writes (a backup, or a database no process has open) is
        # read without locks or a -shm file left behind.
        conn = sqlite3.connect(readonly_uri(str(path)) + "&immutable=1", uri=True,
                               isolation_level=None)
    except sqlite3.Error as e:
        raise BackupError(f"{path} cannot be opened as a database: {e}") from e
    conn.row_factory = sqlite3.Row
    try:
        integrity = str(conn.execute("PRAGMA integrity_check").fetchone()[0])
        if integrity != "ok":
            raise BackupError(f"{path} fails SQLite's integrity check: {integrity}")
        conn.execute("BEGIN")
        got = _facts(conn, expected.run_id if expected else None)
        conn.execute("COMMIT")
    except sqlite3.DatabaseError as e:
        raise BackupError(f"{path} is not a usable station database: {e}") from e
    finally:
        conn.close()
    if expected is not None:
        if got.runs != expected.runs:
            raise BackupError(f"{path} holds {got.runs} runs, the database {expected.runs}")
        if got.sha256 != expected.sha256:
            raise BackupError(f"{path}: run {expected.run_id}'s recording has SHA-256 "
                              f"{got.sha256}, the database's is {expected.sha256}")
    return got


def _facts(conn: sqlite3.Connection, run_id: int | None = None) -> Check:
    """Run count and the recording digest of `run_id` (default: the newest ended run with
    raw data), read in the connection's current transaction."""
    runs = int(conn.execute("SELECT count(*) FROM runs").fetchone()[0])
    if run_id is None:
        row = conn.execute(
            "SELECT r.id FROM runs r WHERE r.status IN ('finished', 'aborted') AND EXISTS "
            "(SELECT 1 FROM raw_chunks c WHERE c.run_id = r.id) ORDER BY r.id DESC LIMIT 1"
        ).fetchone()
        run_id = None if row is None else int(row[0])
    sha = None
    if run_id is not None:
        try:
            sha = hashlib.sha256(recording_to_bytes(stored_run(conn, run_id).recording())
                                 ).hexdigest()
        except StoredRunError as e:
            sha = f"unreadable: {e}"
    return Check("ok", runs, run_id, sha)


def holders(db_path: Path) -> bool:
    """Whether another process has the database open (see the module docstring). Call it
    while this process has no connection to the database open: closing the file here
    would drop the POSIX locks SQLite holds on it in this process."""
    shm = Path(f"{db_path}-shm")
    try:
        fd = os.open(shm, os.O_RDWR)
    except FileNotFoundError:
        return False  # no connection in WAL mode has the database open
    try:
        try:
            fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB, 1, _SHM_DMS_BYTE)
        except OSError:
            return True
        fcntl.lockf(fd, fcntl.LOCK_UN, 1, _SHM_DMS_BYTE)
        return False
    finally:
        os.close(fd)


def _create_private(path: Path) -> None:
    with contextlib.suppress(FileExistsError):
        os.close(os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, FILE_MODE))


def _copy_file(src: Path, dst: Path) -> None:
    """A byte copy made durable (fsync) before it is used."""
    _create_private(dst)
    with open(src, "rb") as f, open(dst, "wb") as g:
        while chunk := f.read(1 << 20):
            g.write(chunk)
        g.flush()
        os.fsync(g.fileno())
