"""Queries of the outbox: results waiting for, or done with, delivery to the MES or the fleet.

The runner inserts a row in the transaction that finishes a run (`status 'pending'`); the
push task (station.mes.push) delivers it and records the outcome here, so that delivery
state survives restarts and admins can see it. A row is `delivered` once the MES answered
2xx, `failed` when the MES refused it for good (a 4xx other than 408/429), and otherwise
stays `pending` with `next_attempt_at` pushed back.

Each row has a `destination` (migration 0005): `mes` (what the runner queues) or `fleet`
(station.mes.fleet queues one per ended run). Each pusher reads and marks only its own.
"""

from __future__ import annotations

import json
import sqlite3
import uuid
from dataclasses import dataclass
from typing import Any

from station.store.db import Database
from station.store.timestamps import utcnow

STATUSES = ("pending", "delivered", "failed")
DESTINATIONS = ("mes", "fleet")
_COLUMNS = (
    "id, run_id, payload, idempotency_key, status, attempts, next_attempt_at, last_error, "
    "created_at, delivered_at, destination"
)


@dataclass(frozen=True)
class OutboxRow:
    id: int
    run_id: int | None
    payload: str  # JSON text, sent as is
    idempotency_key: str
    status: str
    attempts: int
    next_attempt_at: str
    last_error: str | None
    created_at: str
    delivered_at: str | None
    destination: str = "mes"

    @classmethod
    def from_row(cls, r: sqlite3.Row) -> OutboxRow:
        return cls(
            id=int(r["id"]), run_id=r["run_id"], payload=str(r["payload"]),
            idempotency_key=str(r["idempotency_key"]), status=str(r["status"]),
            attempts=int(r["attempts"]), next_attempt_at=str(r["next_attempt_at"]),
            last_error=r["last_error"], created_at=str(r["created_at"]),
            delivered_at=r["delivered_at"], destination=str(r["destination"]),
        )


@dataclass(frozen=True)
class DeliveryState:
    """What the admin page shows: counts by status, the oldest waiting row, recent rows."""

    pending: int
    delivered: int
    failed: int
    oldest_pending_at: str | None
    last_delivered_at: str | None
    rows: list[OutboxRow]


def enqueue(
    conn: sqlite3.Connection, run_id: int | None, payload: dict[str, Any],
    key: str | None = None, destination: str = "mes",
) -> str:
    """Add a result to deliver, on the caller's write transaction (the one that finishes
    the run, so a finished run always has its row); returns the idempotency key.

    The payload is what the MES receives, normally `station.mes.records.run_record(conn,
    run_id)` read on the same connection. The key is unique per result, so the MES can
    recognise a re-delivery after a lost response or a station restart.
    """
    if destination not in DESTINATIONS:
        raise ValueError(f"outbox destination must be one of {DESTINATIONS}, got {destination!r}")
    key = key or f"run-{run_id}-{uuid.uuid4().hex}"
    conn.execute(
        "INSERT INTO outbox (run_id, payload, idempotency_key, next_attempt_at, created_at, "
        "destination) VALUES (?, ?, ?, ?, ?, ?)",
        (run_id, json.dumps(payload, allow_nan=False, separators=(",", ":")), key,
         utcnow(), utcnow(), destination),
    )
    return key


def due(db: Database, now: str | None = None, limit: int = 20,
        destination: str = "mes") -> list[OutboxRow]:
    """Pending rows of `destination` whose next attempt is due, oldest first."""
    rows = db.query(
        f"SELECT {_COLUMNS} FROM outbox WHERE destination = ? AND status = 'pending' "
        "AND next_attempt_at <= ? ORDER BY next_attempt_at, id LIMIT ?",
        (destination, now or utcnow(), limit),
    )
    return [OutboxRow.from_row(r) for r in rows]


def next_attempt_at(db: Database, destination: str = "mes") -> str | None:
    """When the earliest pending row of `destination` is due (None: nothing pending)."""
    row = db.query_one("SELECT min(next_attempt_at) FROM outbox WHERE destination = ? "
                       "AND status = 'pending'", (destination,))
    return None if row is None else row[0]


def mark_delivered(db: Database, row_id: int) -> None:
    with db.write() as conn:
        conn.execute(
            "UPDATE outbox SET status = 'delivered', attempts = attempts + 1, "
            "delivered_at = ?, last_error = NULL WHERE id = ? AND status = 'pending'",
            (utcnow(), row_id),
        )


def schedule_retry(db: Database, row_id: int, next_at: str, error: str) -> None:
    with db.write() as conn:
        conn.execute(
            "UPDATE outbox SET attempts = attempts + 1, next_attempt_at = ?, last_error = ? "
            "WHERE id = ? AND status = 'pending'",
            (next_at, error, row_id),
        )


def mark_failed(db: Database, row_id: int, error: str) -> None:
    with db.write() as conn:
        conn.execute(
            "UPDATE outbox SET status = 'failed', attempts = attempts + 1, last_error = ? "
            "WHERE id = ? AND status = 'pending'",
            (error, row_id),
        )


def requeue(db: Database, row_id: int) -> bool:
    """Send a failed row again (after the MES side was fixed); False if it is not failed."""
    with db.write() as conn:
        cur = conn.execute(
            "UPDATE outbox SET status = 'pending', next_attempt_at = ? "
            "WHERE id = ? AND status = 'failed'",
            (utcnow(), row_id),
        )
    return cur.rowcount == 1


def get(db: Database, row_id: int) -> OutboxRow | None:
    r = db.query_one(f"SELECT {_COLUMNS} FROM outbox WHERE id = ?", (row_id,))
    return None if r is None else OutboxRow.from_row(r)


def list_rows(db: Database, status: str | None = None, limit: int = 100) -> list[OutboxRow]:
    """Rows newest first, optionally of one status."""
    if status is not None and status not in STATUSES:
        raise ValueError(f"outbox status must be one of {STATUSES}, got {status!r}")
    if status is None:
        rows = db.query(f"SELECT {_COLUMNS} FROM outbox ORDER BY id DESC LIMIT ?", (limit,))
    else:
        rows = db.query(
            f"SELECT {_COLUMNS} FROM outbox WHERE status = ? ORDER BY id DESC LIMIT ?",
            (status, limit),
        )
    return [OutboxRow.from_row(r) for r in rows]


def delivery_state(db: Database, recent: int = 50) -> DeliveryState:
    """Counts by status and the most recent rows (failed and pending first)."""
    with db.read() as conn:
        counts = dict.fromkeys(STATUSES, 0)
        for r in conn.execute("SELECT status, count(*) FROM outbox GROUP BY status"):
            counts[str(r[0])] = int(r[1])
        oldest = conn.execute(
            "SELECT min(created_at) FROM outbox WHERE status = 'pending'"
        ).fetchone()[0]
        last = conn.execute(
            "SELECT max(delivered_at) FROM outbox WHERE status = 'delivered'"
        ).fetchone()[0]
        rows = conn.execute(
            f"SELECT {_COLUMNS} FROM outbox ORDER BY (status = 'delivered'), id DESC LIMIT ?",
            (recent,),
        ).fetchall()
    return DeliveryState(
        pending=counts["pending"], delivered=counts["delivered"], failed=counts["failed"],
        oldest_pending_at=oldest, last_delivered_at=last,
        rows=[OutboxRow.from_row(r) for r in rows],
    )
