"""Injected faults on the simulated station, one test per fault (issue 4).

Real protocols at the boundary: the fixture is a pymodbus server on loopback, the IMU
sends KVH packets on a pty; the runner drives them through its production drivers. A
short two-sequence profile keeps each test to a few seconds: the PASS/FAIL limits are
not the point here (two sequences cannot observe all 24 parameters), what happens to
the run, the fixture and the stored data is.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from station.config import load_profile, profile_with
from station.runner.service import StationService
from station.runner.sim import build_sim_station
from station.store import queries
from station.store import raw as raw_store
from station.store import runs as runs_store
from station.store.db import Database, open_database

pytestmark = pytest.mark.timeout(120)


def short_profile(order: tuple[str, ...] = ("1", "2")):
    return profile_with(load_profile(), **{
        "sequences.order": list(order), "windows.length_s": 2.0, "motion.settle_s": 0.5,
    })


async def run_with_fault(tmp_path: Path, inject, when: str, *, speed: float = 50.0,
                         order: tuple[str, ...] = ("1", "2"), **kw):
    """Start a run, call `await inject(service)` when sequence s0 first reaches tile
    state `when`, return (service, db, outcome)."""
    db = open_database(tmp_path / "station.db")
    svc = await build_sim_station(db, short_profile(order), "navigation", 1, speed,
                                  sample_rate_hz=200.0, **kw)
    await svc.start()
    fired = asyncio.Event()

    async def watch() -> None:
        async for e in svc.subscribe():
            if (not fired.is_set() and e.kind == "sequence" and e.data.get("key") == "s0"
                    and e.data.get("state") == when):
                fired.set()
                await inject(svc)

    watcher = asyncio.create_task(watch())
    try:
        rid = await svc.start_run("SN-FAULT", "tester")
        outcome = await asyncio.wait_for(svc.wait(rid), 90)
    finally:
        # Judged at the fixture's own time (ahead of the last IMU sample) plus a little:
        # a stopped axis stands still then, a rotation left running would still turn.
        model = svc.sim.model
        t = model.command_time() + 0.5
        moving = (model.fixture.inner.state(t).moving, model.fixture.outer.state(t).moving)
        await svc.stop()
        watcher.cancel()
    assert fired.is_set(), "the fault was never injected"
    return svc, db, outcome, moving


def attempts(db: Database, run_id: int) -> list[tuple[str, int, str]]:
    with db.read() as conn:
        rows = queries.sequence_results(conn, run_id)
    return [(r["seq_key"], r["attempt"], r["status"]) for r in rows]


def assert_aborted(db: Database, outcome, moving, by: str, words: str) -> None:
    assert outcome.outcome == "ABORTED"
    assert words in outcome.reasons[0]
    run = runs_store.get_run(db, outcome.run_id)
    assert run["status"] == "aborted" and run["outcome"] == "ABORTED"
    assert run["aborted_by"] == by
    assert moving == (False, False), "the fixture must be stopped"
    # Data kept: raw chunks of the interrupted attempt are still there, events tell why.
    assert raw_store.chunk_count(db, outcome.run_id) > 0
    kinds = {r["kind"] for r in db.query("SELECT kind FROM events WHERE run_id = ?",
                                         (outcome.run_id,))}
    assert "fault" in kinds
    assert db.integrity_check() == "ok"


async def test_imu_corruption_in_a_window_repeats_the_sequence(tmp_path: Path) -> None:
    # Injected when sequence s0 starts rotating: the burst reaches the station's data a
    # little later (the simulator runs ahead of the data it has sent), inside s0's
    # capture unless the machine is very loaded, when it may hit the next sequence.
    async def inject(svc: StationService) -> None:
        svc.sim.imu_device.corrupt(5)

    _, db, outcome, _ = await run_with_fault(tmp_path, inject, "rotating")
    assert outcome.outcome != "ABORTED"
    with db.read() as conn:
        rows = queries.sequence_results(conn, outcome.run_id)
    failed = [r for r in rows if r["status"] == "failed"]
    assert len(failed) == 1, [(r["seq_key"], r["failure_reason"]) for r in rows]
    bad = failed[0]
    assert "CRC errors" in bad["failure_reason"] and "missing" in bad["failure_reason"]
    # Repeated, and every sequence ends with a good attempt.
    assert (bad["seq_key"], bad["attempt"] + 1, "ok") in attempts(db, outcome.run_id)
    assert {r["seq_key"] for r in rows if r["status"] == "ok"} == {"s0", "s1"}
    imu_events = db.query("SELECT message FROM events WHERE kind = 'imu'")
    assert any("CRC errors" in e["message"] for e in imu_events)
    # The broken attempt's data are kept; the good attempt has no gap.
    good = raw_store.read_sequence(db, outcome.run_id, "calibration", bad["seq_key"],
                                   bad["attempt"] + 1)
    assert (good.index[1:] - good.index[:-1] == 1).all() and good.missing == 0
    assert raw_store.read_sequence(db, outcome.run_id, "calibration", bad["seq_key"],
                                   bad["attempt"]).n > 0


async def test_fixture_fault_is_reset_and_the_sequence_repeated(tmp_path: Path) -> None:
    async def inject(svc: StationService) -> None:
        svc.sim.fixture_server.inject_fault("outer", 10)

    _, db, outcome, _ = await run_with_fault(tmp_path, inject, "rotating")
    assert outcome.outcome != "ABORTED"
    with db.read() as conn:
        rows = queries.sequence_results(conn, outcome.run_id)
    assert rows[0]["status"] == "failed" and "overcurrent" in rows[0]["failure_reason"]
    assert ("s0", 2, "ok") in attempts(db, outcome.run_id)


async def test_estop_aborts_with_reason_and_keeps_data(tmp_path: Path) -> None:
    async def inject(svc: StationService) -> None:
        svc.sim.fixture_server.set_estop(True)

    _, db, outcome, moving = await run_with_fault(tmp_path, inject, "rotating")
    assert_aborted(db, outcome, moving, "estop", "emergency stop")


async def test_dropped_modbus_connection_aborts(tmp_path: Path) -> None:
    async def inject(svc: StationService) -> None:
        svc.sim.fixture_server.drop_connections()

    _, db, outcome, moving = await run_with_fault(tmp_path, inject, "rotating")
    assert_aborted(db, outcome, moving, "fixture", "lost the fixture connection")


async def test_heartbeat_loss_aborts(tmp_path: Path) -> None:
    # At speed 10 the fixture's watchdog (10 s of fixture time = 1 s wall) trips during
    # the 12 s rotation of sequence 1, while the station has stopped its heartbeat.
    async def inject(svc: StationService) -> None:
        await svc.fixture.stop_heartbeat()

    # (If the trip came only after the rotation, the move to sequence 2 would find it.)
    _, db, outcome, moving = await run_with_fault(tmp_path, inject, "rotating", speed=10.0)
    assert_aborted(db, outcome, moving, "heartbeat", "heartbeat lost")


async def test_imu_silence_aborts(tmp_path: Path) -> None:
    # The link stalls for longer than the runner's 3 s silence limit.
    async def inject(svc: StationService) -> None:
        svc.sim.imu_device.pause(4.0)

    _, db, outcome, moving = await run_with_fault(tmp_path, inject, "rotating")
    assert_aborted(db, outcome, moving, "imu", "no IMU data")


async def test_operator_abort(tmp_path: Path) -> None:
    async def inject(svc: StationService) -> None:
        await svc.abort(svc.current.run_id, "alice", "unit mounted upside down")

    _, db, outcome, moving = await run_with_fault(tmp_path, inject, "rotating")
    assert_aborted(db, outcome, moving, "alice", "upside down")


async def test_sequence_failing_every_attempt_fails_the_run(tmp_path: Path) -> None:
    db = open_database(tmp_path / "station.db")
    svc = await build_sim_station(db, short_profile(), "navigation", 1, 50.0,
                                  sample_rate_hz=200.0)
    await svc.start()

    async def corrupt_every_window_of_s0() -> None:
        async for e in svc.subscribe():
            if (e.kind == "sequence" and e.data.get("key") == "s0"
                    and e.data.get("state") == "averaging"):
                svc.sim.imu_device.corrupt(3)

    watcher = asyncio.create_task(corrupt_every_window_of_s0())
    try:
        rid = await svc.start_run("SN-BAD", "tester")
        outcome = await asyncio.wait_for(svc.wait(rid), 90)
        snap = svc.snapshot()
    finally:
        await svc.stop()
        watcher.cancel()
    assert outcome.outcome == "FAIL"
    assert "failed 3 times" in outcome.reasons[0] and "CRC" in outcome.reasons[0]
    assert [a for a in attempts(db, rid) if a[0] == "s0"] == [
        ("s0", 1, "failed"), ("s0", 2, "failed"), ("s0", 3, "failed")]
    assert snap["tiles"][0]["state"] == "failed" and snap["outcome"] == "FAIL"
    run = runs_store.get_run(db, rid)
    assert (run["status"], run["outcome"]) == ("finished", "FAIL")
    # A FAIL is a result: it goes to the MES like a PASS.
    assert db.query_one("SELECT COUNT(*) FROM outbox WHERE run_id = ?", (rid,))[0] == 1
