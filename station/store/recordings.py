"""A run's recording as the station serves it, and the SHA-256 digest of those bytes.

    body, digest = recording_file(db, run_id)   # the .npz of both downloads (page and API)
    digest = recording_digest(db, run_id)       # for the certificate (made once, then read)

The file is the run's raw data read by the one reader (`stored_run.py`) and written as a
recording (docs/formats.md section 1). Once the run has ended its data no longer change,
so the digest of the first file made then is stored (migrations/0006) and every later
certificate names that file; a run still going has no digest yet. Making the file reads
and compresses all the raw data (about 1.5 s for a Table 1 run at 1 kHz), which is why
the digest is kept rather than made again for every certificate.
"""

from __future__ import annotations

import hashlib
import sqlite3
from dataclasses import dataclass

from station import __version__
from station.recording import recording_to_bytes
from station.states import RunStatus
from station.store.db import Database
from station.store.stored_run import StoredRunDataError, StoredRunError, stored_run

#: Run statuses after which the raw data are final.
ENDED = (RunStatus.FINISHED, RunStatus.ABORTED)


@dataclass(frozen=True)
class RecordingDigest:
    """The recording file of a run as first served after it ended."""

    run_id: int
    sha256: str  # hex
    size_bytes: int
    software_version: str  # of the station that made the file
    created_at: str


@dataclass(frozen=True)
class RecordingFile:
    body: bytes
    serial: str
    digest: RecordingDigest | None  # None while the run has not ended


def stored_digest(conn: sqlite3.Connection, run_id: int) -> RecordingDigest | None:
    row = conn.execute(
        "SELECT run_id, sha256, size_bytes, software_version, created_at "
        "FROM recording_digests WHERE run_id = ?", (run_id,)).fetchone()
    return None if row is None else RecordingDigest(
        int(row["run_id"]), row["sha256"], int(row["size_bytes"]), row["software_version"],
        row["created_at"])


def recording_file(db: Database, run_id: int) -> RecordingFile:
    """The run's recording file. Raises StoredRunError (no raw data; StoredRunDataError:
    damaged) or station.recording.RecordingError, as the one reader does."""
    with db.read() as conn:
        row = conn.execute("SELECT status FROM runs WHERE id = ?", (run_id,)).fetchone()
        if row is None:
            raise StoredRunError(f"there is no run {run_id}")
        rec = stored_run(conn, run_id).recording()
    body = recording_to_bytes(rec)
    digest = None
    if row["status"] in ENDED:
        digest = _keep(db, run_id, body)
    return RecordingFile(body, rec.serial, digest)


def recording_digest(db: Database, run_id: int) -> RecordingDigest | None:
    """The digest of the run's recording: stored, or made now if the run has ended.
    None: the run is still going or has no raw data to make a recording of. Damaged raw
    data raise as in `recording_file` (StoredRunDataError, RecordingError)."""
    with db.read() as conn:
        known = stored_digest(conn, run_id)
    if known is not None:
        return known
    try:
        return recording_file(db, run_id).digest
    except StoredRunDataError:
        raise
    except StoredRunError:
        return None


def _keep(db: Database, run_id: int, body: bytes) -> RecordingDigest:
    sha = hashlib.sha256(body).hexdigest()
    with db.write() as conn:
        # A concurrent first request may have stored it already: the first one stays.
        conn.execute(
            "INSERT OR IGNORE INTO recording_digests (run_id, sha256, size_bytes, "
            "software_version) VALUES (?, ?, ?, ?)", (run_id, sha, len(body), __version__))
        digest = stored_digest(conn, run_id)
    assert digest is not None
    return digest
