"""A disk that fills during a calibration must not lose data (issue 20, a full disk).

The database lives on a tmpfs of its own, mounted by the test (root only). A first run
PASSes; during a second one a file takes every free byte. The writes wait in memory with
a warning naming the disk and its free space; when the raw-data buffer (made small here:
`raw_buffer_s`) would overflow, the run ends ABORTED naming the disk and its free space.
The database is consistent, the first run's recording unchanged, no sequence is stored
complete without its raw data, and once the file is removed the run is resumed to PASS.
A run is refused at start when the disk has not the room for it.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import os
import sqlite3
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from station.config import load_profile, profile_with
from station.runner.sim import build_sim_station
from station.store import disk, queries
from station.store import raw as raw_store
from station.store import runs as runs_store
from station.store.db import open_database
from station.store.recordings import recording_file
from tests.fleet_support import CLI

pytestmark = [
    pytest.mark.slow, pytest.mark.timeout(300),
    pytest.mark.skipif(os.geteuid() != 0, reason="mounting a tmpfs (the small disk the "
                       "test fills) needs root"),
]

RATE_HZ = 200.0
SPEED = 20.0
#: Long enough for the warning (after 2 s of waiting) before the overflow, at SPEED.
BUFFER_S = 80.0


def quick_profile() -> Any:
    """All 17 sequences with 1 s windows and fast moves (as tests/web_live.py's), wide
    sigma limits: the test is about storage, not accuracy."""
    changes: dict[str, Any] = {
        "windows.length_s": 1.0, "motion.settle_s": 0.2, "motion.rate_dps": 90.0,
        "motion.acc_dps2": 360.0, "motion.travel_rate_dps": 180.0,
        "motion.travel_acc_dps2": 720.0, "stillness.window_s": 0.2,
        "limits.residual_rms_max_mps2": 2e-3, "profile.name": "disk-full-test",
    }
    for g in ("gyro_scale", "gyro_asym", "gyro_orth", "accel_scale", "accel_asym",
              "accel_mis", "accel_bias"):
        changes[f"limits.groups.{g}.max_sigma"] = 1000
    return profile_with(load_profile(), **changes)


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    def mount(size_mb: int) -> Path:
        where = tmp_path / f"disk{size_mb}"
        where.mkdir()
        subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "tmpfs", str(where)],
                       check=True)
        mounted.append(where)
        return where

    mounted: list[Path] = []
    yield mount  # type: ignore[misc]
    for where in mounted:
        subprocess.run(["umount", "-l", str(where)], check=False)


def fill(where: Path) -> Path:
    """A file that takes every free byte of the disk at `where`."""
    path = where / "filler"
    block = b"\0" * (1 << 16)
    with open(path, "wb", buffering=0) as f:
        try:
            while True:
                f.write(block)
        except OSError:
            pass
        for size in (4096, 512, 1):
            try:
                while True:
                    f.write(block[:size])
            except OSError:
                pass
    return path


def empty_wal_then_fill(db_path: Path, where: Path) -> Path:
    """Checkpoint the station's WAL into the database and truncate it, then fill the disk:
    the WAL left by the earlier run would otherwise be rewritten in place after the next
    checkpoint, so the run's next writes might need no new byte of the disk for a while
    (the test then depended on how large that WAL happened to be)."""
    conn = sqlite3.connect(db_path)
    try:
        for _ in range(200):
            busy, _, _ = conn.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()
            if busy == 0:
                break
            time.sleep(0.01)
        else:
            raise AssertionError("the WAL could not be checkpointed: a reader held it")
    finally:
        conn.close()
    return fill(where)


def digest(db: Any, run_id: int) -> str:
    return hashlib.sha256(recording_file(db, run_id).body).hexdigest()


def assert_ok_sequences_hold_their_raw_data(db: Any, run_id: int) -> int:
    """Every sequence stored ok has contiguous raw data over both its windows."""
    with db.read() as conn:
        rows = queries.sequence_results(conn, run_id)
    ok = [r for r in rows if r["status"] == "ok"]
    for r in ok:
        data = raw_store.read_sequence(db, run_id, r["phase"], r["seq_key"], r["attempt"])
        assert data.n > 0, r["seq_key"]
        assert np.all(np.diff(data.index) == 1), f"{r['seq_key']}: raw data with a hole"
        dt = 1.0 / RATE_HZ
        assert data.t[0] <= r["start_t0"] + dt and data.t[-1] >= r["end_t1"] - dt, \
            f"{r['seq_key']}: raw data [{data.t[0]}, {data.t[-1]}] do not cover its windows " \
            f"[{r['start_t0']}, {r['end_t1']}]"
    return len(ok)


async def test_a_disk_filled_during_a_run_aborts_it_resumably_and_loses_nothing(small_disk):
    where = small_disk(40)
    path = where / "station.db"
    db = open_database(path)
    svc = await build_sim_station(db, quick_profile(), "navigation", 3, SPEED,
                                  sample_rate_hz=RATE_HZ)
    svc.raw_buffer_s = BUFFER_S
    await svc.start()
    warnings: list[str] = []
    filler: list[Path] = []
    try:
        first = await svc.start_run("SN-EARLIER", "tester")
        earlier = await asyncio.wait_for(svc.wait(first), 120)
        assert earlier.outcome == "PASS", earlier.reasons
        first_digest = digest(db, first)

        async def watch() -> None:
            async for e in svc.subscribe():
                if not filler and e.kind == "sequence" and e.data.get("key") == "s3" \
                        and e.data.get("state") == "rotating":
                    filler.append(await asyncio.to_thread(empty_wal_then_fill, path, where))
                if e.kind == "storage" and e.level == "warning":
                    warnings.append(e.message)

        watcher = asyncio.create_task(watch())
        rid = await svc.start_run("SN-FULL", "tester")
        outcome = await asyncio.wait_for(svc.wait(rid), 150)
        watcher.cancel()
        assert filler, "the disk was never filled"
        assert outcome.outcome == "ABORTED", outcome.reasons
        reason = outcome.reasons[0]
        assert str(where) in reason and "free" in reason and "disk is full" in reason, reason
        assert f"more than the {int(BUFFER_S * RATE_HZ)}" in reason, reason
        # Warned first, naming the disk and its free space, while the run went on.
        assert warnings and str(where) in warnings[0] and "free" in warnings[0], warnings
        assert "kept in memory" in warnings[0]

        assert db.integrity_check() == "ok"
        assert digest(db, first) == first_digest
        assert_ok_sequences_hold_their_raw_data(db, rid)
        status = runs_store.get_run(db, rid)["status"]
        assert status in ("interrupted", "running"), status

        # Space is freed: the run is resumed, reusing only complete sequences, to PASS.
        filler[0].unlink()
        again = await svc.resume(rid, "tester")
        final = await asyncio.wait_for(svc.wait(again), 150)
        assert final.outcome == "PASS", final.reasons
        assert assert_ok_sequences_hold_their_raw_data(db, rid) >= 17
        assert db.integrity_check() == "ok"
        assert digest(db, first) == first_digest
    finally:
        await svc.stop()
        db.close()


async def test_a_run_is_refused_at_start_when_the_disk_has_not_the_room(small_disk):
    where = small_disk(8)  # less than disk.MIN_FREE_BYTES
    db = open_database(where / "station.db")
    svc = await build_sim_station(db, quick_profile(), "navigation", 3, SPEED,
                                  sample_rate_hz=RATE_HZ)
    try:
        with pytest.raises(disk.DiskTooSmall) as e:
            await svc.start_run("SN-NO-ROOM", "tester")
        message = str(e.value)
        assert str(where) in message and "MB free" in message and "needs about" in message
        assert runs_store.list_runs(db) == []
        # The panel's figures, and `db status`'s.
        shown = svc.snapshot()["disk"]
        assert shown["folder"] == str(where) and shown["free_bytes"] < disk.MIN_FREE_BYTES
        assert "MB free" in shown["description"] and shown["days_left"] is None
    finally:
        await svc.stop()
        db.close()
    p = subprocess.run([*CLI, "db", "status", "--db", str(where / "station.db"), "--json"],
                       capture_output=True, text=True, timeout=60)
    status = json.loads(p.stdout)["disk"]
    assert status["folder"] == str(where) and status["total_bytes"] == 8 * 1024 * 1024
