"""The events table: what happened during a run, with the IMU sample index it happened at."""

from __future__ import annotations

import json
import sqlite3
from typing import Any

from station.store.db import Database
from station.store.timestamps import utcnow

LEVELS = ("debug", "info", "warning", "error")


def add_event(
    conn: sqlite3.Connection, *, run_id: int | None, kind: str, message: str,
    level: str = "info", sample_index: int | None = None, data: dict[str, Any] | None = None,
    ts: str | None = None,
) -> int:
    if level not in LEVELS:
        raise ValueError(f"event level must be one of {LEVELS}, got {level!r}")
    return int(conn.execute(
        "INSERT INTO events (run_id, ts, sample_index, kind, level, message, data) "
        "VALUES (?, ?, ?, ?, ?, ?, ?)",
        (run_id, ts or utcnow(), sample_index, kind, level, message,
         json.dumps(data or {}, default=str)),
    ).lastrowid)


def run_events(db: Database, run_id: int, *, after_id: int = 0,
               limit: int = 10_000) -> list[dict[str, Any]]:
    rows = db.query(
        "SELECT * FROM events WHERE run_id = ? AND id > ? ORDER BY id LIMIT ?",
        (run_id, after_id, limit),
    )
    out = []
    for r in rows:
        d = dict(r)
        d["data"] = json.loads(d["data"])
        out.append(d)
    return out
