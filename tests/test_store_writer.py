"""The writer thread (station.store.writer) on a real SQLite file, against a real second
connection that holds the write lock."""

from __future__ import annotations

import asyncio
import sqlite3
import threading
import time
from pathlib import Path

import pytest

from station.store.db import Database
from station.store.writer import DatabaseBusy


def hold_lock(path: Path, seconds: float) -> threading.Event:
    """Another connection takes the write lock (BEGIN IMMEDIATE) for `seconds`."""
    locked = threading.Event()

    def run() -> None:
        conn = sqlite3.connect(path, isolation_level=None)
        conn.execute("BEGIN IMMEDIATE")
        locked.set()
        time.sleep(seconds)
        conn.execute("COMMIT")
        conn.close()

    threading.Thread(target=run, daemon=True).start()
    assert locked.wait(5)
    return locked


def insert(serial: str):
    return lambda conn: conn.execute("INSERT INTO units (serial) VALUES (?)",
                                     (serial,)).lastrowid


def test_jobs_run_in_order_and_return_their_result(db: Database) -> None:
    futures = [db.submit(insert(f"SN-{i}")) for i in range(50)]
    ids = [f.result(10) for f in futures]
    assert ids == sorted(ids)
    assert [r[0] for r in db.query("SELECT serial FROM units ORDER BY id")] == \
        [f"SN-{i}" for i in range(50)]


def test_an_error_reaches_the_caller_and_rolls_back(db: Database) -> None:
    def bad(conn: sqlite3.Connection) -> None:
        conn.execute("INSERT INTO units (serial) VALUES ('SN-X')")
        conn.execute("INSERT INTO units (serial) VALUES ('SN-X')")  # UNIQUE

    with pytest.raises(sqlite3.IntegrityError):
        db.submit(bad).result(10)
    assert db.query_one("SELECT count(*) FROM units")[0] == 0


def test_a_lock_held_elsewhere_is_waited_out_and_reported(db: Database, tmp_path: Path) -> None:
    hold_lock(tmp_path / "station.db", 2.5)
    waits: list[float] = []
    t0 = time.monotonic()
    first = db.submit(insert("SN-1"), on_wait=lambda s, _e: waits.append(s))
    second = db.submit(insert("SN-2"))  # queued behind, keeps its place
    assert first.result(30) < second.result(30)
    assert time.monotonic() - t0 >= 2.0
    assert waits and waits == sorted(waits) and waits[-1] >= 1.0


def test_a_lock_held_past_the_patience_fails_with_the_database_named(
        db: Database, tmp_path: Path) -> None:
    hold_lock(tmp_path / "station.db", 3.0)
    with pytest.raises(DatabaseBusy, match=r"station\.db has been locked by another process"):
        db.submit(insert("SN-1"), patience_s=1.0).result(30)


async def test_the_event_loop_runs_on_while_a_write_waits(db: Database,
                                                          tmp_path: Path) -> None:
    hold_lock(tmp_path / "station.db", 2.0)
    ticks = 0

    async def tick() -> None:
        nonlocal ticks
        while True:
            await asyncio.sleep(0.05)
            ticks += 1

    ticker = asyncio.create_task(tick())
    await db.run_write(insert("SN-1"))
    ticker.cancel()
    assert ticks >= 20  # the loop was never blocked for the two seconds


def test_close_finishes_the_queued_writes(tmp_path: Path) -> None:
    db = Database(tmp_path / "s.db")
    db.migrate()
    for i in range(20):
        db.submit(insert(f"SN-{i}"))
    db.close()
    again = Database(tmp_path / "s.db")
    assert again.query_one("SELECT count(*) FROM units")[0] == 20
    again.close()
