"""Raw IMU data chunks: written as they arrive (about one second each), read back whole.

A chunk holds consecutive samples of one attempt at one sequence: the decoded arrays
(codec 'npz': an .npz of t (n,), dtheta (n, 3), dv (n, 3), counter (n,),
status (n,)) and the packets exactly as received. One chunk, one transaction: a crash
loses at most the chunk being filled.
"""

from __future__ import annotations

import io
import sqlite3
from dataclasses import dataclass

import numpy as np

from station.store.db import Database

CODEC = "npz"


@dataclass(frozen=True)
class RawData:
    """The samples of one sequence attempt, in index order.

    index : (N,) int64 sample-clock indices; t : (N,) s, end of each increment;
    dtheta : (N, 3) rad; dv : (N, 3) m/s; counter, status : (N,) int64 as received.
    """

    index: np.ndarray
    t: np.ndarray
    dtheta: np.ndarray
    dv: np.ndarray
    counter: np.ndarray
    status: np.ndarray
    missing: int
    crc_errors: int

    @property
    def n(self) -> int:
        return len(self.t)


def encode_arrays(t: np.ndarray, dtheta: np.ndarray, dv: np.ndarray, counter: np.ndarray,
                  status: np.ndarray) -> bytes:
    # Uncompressed: sensor noise hardly compresses, and at a simulator's 50x speed the
    # compression cost made the station fall behind the IMU.
    buf = io.BytesIO()
    np.savez(
        buf, t=np.asarray(t, dtype=np.float64), dtheta=np.asarray(dtheta, dtype=np.float64),
        dv=np.asarray(dv, dtype=np.float64), counter=np.asarray(counter, dtype=np.int64),
        status=np.asarray(status, dtype=np.int64),
    )
    return buf.getvalue()


def decode_arrays(blob: bytes) -> dict[str, np.ndarray]:
    with np.load(io.BytesIO(blob), allow_pickle=False) as z:
        return {k: z[k] for k in ("t", "dtheta", "dv", "counter", "status")}


def add_chunk(
    conn: sqlite3.Connection, *, run_id: int, phase: str, seq_key: str, attempt: int,
    first_sample_index: int, t: np.ndarray, dtheta: np.ndarray, dv: np.ndarray,
    counter: np.ndarray, status: np.ndarray, packets: bytes | None = None,
    missing: int = 0, crc_errors: int = 0,
) -> int:
    n = len(t)
    if n == 0:
        raise ValueError("a raw chunk needs at least one sample")
    return int(conn.execute(
        "INSERT INTO raw_chunks (run_id, phase, seq_key, attempt, first_sample_index, n, "
        "codec, arrays, packets, missing, crc_errors) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
        (run_id, phase, seq_key, attempt, int(first_sample_index), n, CODEC,
         encode_arrays(t, dtheta, dv, counter, status), packets, int(missing), int(crc_errors)),
    ).lastrowid)


class RawDataError(ValueError):
    """A stored raw chunk cannot be decoded (damaged, or a codec without decoded arrays)."""


def read_sequence(db: Database, run_id: int, phase: str, seq_key: str, attempt: int) -> RawData:
    """All chunks of one attempt, concatenated in sample order (gaps stay gaps)."""
    with db.read() as conn:
        return read_chunks(conn, run_id, phase, seq_key, attempt)


def read_chunks(conn: sqlite3.Connection, run_id: int, phase: str, seq_key: str,
                attempt: int) -> RawData:
    """`read_sequence` on a connection the caller holds (e.g. inside one snapshot)."""
    rows = conn.execute(
        "SELECT first_sample_index, n, codec, arrays, missing, crc_errors FROM raw_chunks "
        "WHERE run_id = ? AND phase = ? AND seq_key = ? AND attempt = ? "
        "ORDER BY first_sample_index",
        (run_id, phase, seq_key, attempt),
    ).fetchall()
    parts: dict[str, list[np.ndarray]] = {k: [] for k in
                                          ("index", "t", "dtheta", "dv", "counter", "status")}
    missing = crc = 0
    for r in rows:
        if r["codec"] != CODEC or r["arrays"] is None:
            raise RawDataError(f"raw chunk codec {r['codec']!r} without decoded arrays: "
                               "re-decode its packets with the IMU codec")
        try:
            a = decode_arrays(r["arrays"])
        except (KeyError, ValueError, OSError, EOFError) as e:
            raise RawDataError(f"raw chunk is not readable (the one from sample "
                               f"{r['first_sample_index']}): {e}") from None
        parts["index"].append(r["first_sample_index"] + np.arange(r["n"], dtype=np.int64))
        for k in ("t", "dtheta", "dv", "counter", "status"):
            parts[k].append(a[k])
        missing += r["missing"]
        crc += r["crc_errors"]
    if not rows:
        return RawData(np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)),
                       np.zeros(0, np.int64), np.zeros(0, np.int64), 0, 0)
    return RawData(*(np.concatenate(parts[k]) for k in
                     ("index", "t", "dtheta", "dv", "counter", "status")), missing, crc)


def chunk_count(db: Database, run_id: int) -> int:
    row = db.query_one("SELECT count(*) FROM raw_chunks WHERE run_id = ?", (run_id,))
    return int(row[0]) if row else 0
