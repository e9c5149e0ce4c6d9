"""A database locked by another process must not abort a calibration (issue 9, part 4).

Another process (a real `sqlite3` connection in a subprocess) takes the write lock with
`BEGIN IMMEDIATE` while the runner is in the middle of its sequences, and holds it for
longer than the station's busy timeout. The run, against the simulated fixture (Modbus on
loopback) and IMU (KVH packets on a pty) at speed 20, goes on: its writes wait in the
writer thread, the raw chunks in memory, the operator sees a warning, and the run ends
PASS with every sample it recorded in raw_chunks.
"""

from __future__ import annotations

import asyncio
import itertools
import sys
import time
from pathlib import Path

import pytest

from station.config import load_profile, profile_with
from station.runner.sim import build_sim_station
from station.store.db import BUSY_TIMEOUT_MS, open_database

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]

HOLD_S = BUSY_TIMEOUT_MS / 1000.0 + 3.0  # longer than any single write may wait

LOCKER = """
import sqlite3, sys, time
conn = sqlite3.connect(sys.argv[1], isolation_level=None)
conn.execute("BEGIN IMMEDIATE")
print("locked", flush=True)
time.sleep(float(sys.argv[2]))
conn.execute("COMMIT")
print("released", flush=True)
"""


async def test_run_survives_a_database_locked_longer_than_the_busy_timeout(tmp_path: Path):
    path = tmp_path / "station.db"
    db = open_database(path)
    profile = profile_with(load_profile(), **{"windows.length_s": 2.0,
                                              "profile.name": "stall-test"})
    svc = await build_sim_station(db, profile, "navigation", 3, 20.0, sample_rate_hz=200.0)
    await svc.start()
    held: dict[str, float] = {}
    warnings: list[str] = []
    panel_warnings: list[str] = []

    async def lock_once() -> None:
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-c", LOCKER, str(path), str(HOLD_S),
            stdout=asyncio.subprocess.PIPE)
        assert proc.stdout is not None
        assert (await proc.stdout.readline()).strip() == b"locked"
        held["from"] = time.monotonic()
        await proc.stdout.readline()
        held["until"] = time.monotonic()
        await proc.wait()

    async def watch() -> None:
        locker = None
        async for e in svc.subscribe():
            if locker is None and e.kind == "sequence" and e.data.get("key") == "s2" \
                    and e.data.get("state") == "rotating":
                locker = asyncio.create_task(lock_once())
            if e.kind == "storage" and e.level == "warning":
                warnings.append(e.message)
                panel_warnings.extend(svc.snapshot()["warnings"])
            if e.kind == "outcome" and locker is not None:
                await locker

    watcher = asyncio.create_task(watch())
    try:
        rid = await svc.start_run("SN-STALL", "tester")
        outcome = await asyncio.wait_for(svc.wait(rid), 200)
        recorder = svc.current.lead.recorder
    finally:
        await svc.stop()
        watcher.cancel()
    assert held.get("until", 0) - held.get("from", 0) >= HOLD_S - 0.5, "the lock was not held"
    assert outcome.outcome == "PASS", outcome.reasons
    # The operator was told, on the panel and in the stored events.
    assert warnings and str(path) in warnings[0] and "locked" in warnings[0]
    assert panel_warnings and "locked by another program" in panel_warnings[0]
    stored = db.query("SELECT level, message FROM events WHERE run_id = ? AND kind = 'storage'",
                      (rid,))
    assert {r["level"] for r in stored} == {"warning", "info"}
    # Every sample the recorder captured is in raw_chunks, each ok attempt contiguous.
    total = db.query_one("SELECT SUM(n) FROM raw_chunks WHERE run_id = ?", (rid,))[0]
    assert total == recorder.samples_stored > 0
    for row in db.query("SELECT seq_key, attempt FROM sequence_results WHERE run_id = ? "
                        "AND status = 'ok'", (rid,)):
        chunks = db.query("SELECT first_sample_index, n FROM raw_chunks WHERE run_id = ? AND "
                          "seq_key = ? AND attempt = ? ORDER BY first_sample_index",
                          (rid, row["seq_key"], row["attempt"]))
        for a, b in itertools.pairwise(chunks):
            assert a["first_sample_index"] + a["n"] == b["first_sample_index"], row["seq_key"]
    assert db.integrity_check() == "ok"
    db.close()
