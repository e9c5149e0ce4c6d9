"""Several units per fixture run (issue 13): one motion program, one run per unit.

The simulated fixture carries N simulated units, each with its own truth on its own
pseudo-terminal; the station reads them with N production serial readers. A short
two-sequence profile at 200 Hz keeps each test to seconds: what happens to each unit's
run is the point (two sequences cannot observe all 24 parameters; the full 4-slot
navigation calibration is tests/test_calibrate_sim.py's acceptance test).
"""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from station.config import ConfigError, load_profile, profile_with, station_config_from_dict
from station.runner.service import StationService
from station.runner.sim import build_sim_station
from station.store import queries
from station.store import raw as raw_store
from station.store import runs as runs_store
from station.store.db import Database, open_database

pytestmark = pytest.mark.timeout(180)


def short_profile():
    return profile_with(load_profile(), **{
        "sequences.order": ["1", "2"], "windows.length_s": 2.0, "motion.settle_s": 0.5,
    })


async def fixture_run(tmp_path: Path, slots: int, serials: list[str | None], *,
                      inject=None, when: tuple[int, str, str] | None = None,
                      speed: float = 20.0) -> tuple[StationService, Database, list]:
    """One fixture run of `slots` simulated units; `await inject(service)` once slot
    `when[0]`'s sequence `when[1]` reaches tile state `when[2]`."""
    db = open_database(tmp_path / "station.db")
    svc = await build_sim_station(db, short_profile(), "navigation", 1, speed,
                                  sample_rate_hz=200.0, slots=slots)
    await svc.start()
    fired = asyncio.Event()

    async def watch() -> None:
        async for e in svc.subscribe():
            run = svc.current
            if (inject is None or fired.is_set() or run is None or when is None
                    or e.kind != "sequence"):
                continue
            slot_of = {u.run_id: u.slot for u in run.units}
            if (slot_of.get(e.run_id) == when[0] and e.data.get("key") == when[1]
                    and e.data.get("state") == when[2]):
                fired.set()
                await inject(svc)

    watcher = asyncio.create_task(watch())
    try:
        await svc.start_fixture_run(serials, "tester")
        outcomes = await asyncio.wait_for(svc.wait_all(), 150)
    finally:
        await svc.stop()
        watcher.cancel()
    if inject is not None:
        assert fired.is_set(), "the fault was never injected"
    return svc, db, outcomes


def attempts(db: Database, run_id: int) -> list[tuple[str, int, str]]:
    with db.read() as conn:
        rows = queries.sequence_results(conn, run_id)
    return [(r["seq_key"], r["attempt"], r["status"]) for r in rows]


async def test_four_slots_one_motion_program_four_runs(tmp_path: Path) -> None:
    svc, db, outcomes = await fixture_run(tmp_path, 4, ["A", "B", "C", "D"])
    assert [o.serial for o in outcomes] == ["A", "B", "C", "D"]
    runs = [runs_store.get_run(db, o.run_id) for o in outcomes]
    assert all(r["status"] == "finished" for r in runs), [o.reasons for o in outcomes]
    # One fixture run links the four runs, each in its slot, each with its own truth.
    assert {r["fixture_run_id"] for r in runs} == {svc.current.fixture_run_id}
    assert [r["slot"] for r in runs] == [1, 2, 3, 4]
    truths = [r["sim_truth"]["errors"]["kxx"] for r in runs]
    assert len(set(truths)) == 4
    for o in outcomes:
        assert attempts(db, o.run_id) == [("s0", 1, "ok"), ("s1", 1, "ok")]
        (missing,) = db.query_one("SELECT COALESCE(SUM(missing), 0) FROM raw_chunks "
                                  "WHERE run_id = ?", (o.run_id,))
        assert missing == 0
        assert db.query_one("SELECT COUNT(*) FROM outbox WHERE run_id = ? AND "
                            "destination = 'mes'", (o.run_id,))[0] == 1
    # The homing and the moves were made once: every run has the same fixture commands.
    moves = [db.query_one("SELECT COUNT(*) FROM events WHERE run_id = ? AND kind = "
                          "'fixture' AND message LIKE 'rotate %'", (o.run_id,))[0]
             for o in outcomes]
    assert len(set(moves)) == 1 and moves[0] > 0
    assert svc.sim.model.fixture.inner is svc.sim.models[3].fixture.inner


async def test_empty_slot_is_left_out(tmp_path: Path) -> None:
    _, db, outcomes = await fixture_run(tmp_path, 3, ["A", None, "C"])
    assert [(o.serial, runs_store.get_run(db, o.run_id)["slot"]) for o in outcomes] == [
        ("A", 1), ("C", 3)]
    assert all(o.outcome != "ABORTED" for o in outcomes)


async def test_unplugged_imu_aborts_only_its_slot(tmp_path: Path) -> None:
    async def unplug(svc: StationService) -> None:
        svc.sim.imu_devices[1].disconnect(600.0)

    _, db, outcomes = await fixture_run(tmp_path, 3, ["A", "B", "C"], inject=unplug,
                                        when=(2, "s0", "rotating"))
    by_serial = {o.serial: o for o in outcomes}
    lost = by_serial["B"]
    assert lost.outcome == "ABORTED" and "lost the IMU" in lost.reasons[0]
    run = runs_store.get_run(db, lost.run_id)
    assert run["aborted_by"] == "imu" and run["status"] == "aborted"
    for serial in ("A", "C"):
        o = by_serial[serial]
        assert runs_store.get_run(db, o.run_id)["status"] == "finished", o.reasons
        assert attempts(db, o.run_id) == [("s0", 1, "ok"), ("s1", 1, "ok")]


async def test_estop_aborts_every_slot(tmp_path: Path) -> None:
    async def estop(svc: StationService) -> None:
        svc.sim.fixture_server.set_estop(True)

    _, db, outcomes = await fixture_run(tmp_path, 3, ["A", "B", "C"], inject=estop,
                                        when=(1, "s0", "rotating"))
    assert [o.outcome for o in outcomes] == ["ABORTED"] * 3
    for o in outcomes:
        run = runs_store.get_run(db, o.run_id)
        assert run["aborted_by"] == "estop" and "emergency stop" in o.reasons[0]
        assert raw_store.chunk_count(db, o.run_id) > 0  # the data so far are kept


async def test_sequence_repeated_only_for_the_slot_whose_checks_failed(tmp_path: Path) -> None:
    async def corrupt(svc: StationService) -> None:
        svc.sim.imu_devices[1].corrupt(5)

    _, db, outcomes = await fixture_run(tmp_path, 3, ["A", "B", "C"], inject=corrupt,
                                        when=(2, "s0", "rotating"))
    by_serial = {o.serial: o for o in outcomes}
    b = attempts(db, by_serial["B"].run_id)
    failed = [a for a in b if a[2] == "failed"]
    assert len(failed) == 1, b
    assert (failed[0][0], failed[0][1] + 1, "ok") in b
    for serial in ("A", "C"):
        assert attempts(db, by_serial[serial].run_id) == [("s0", 1, "ok"), ("s1", 1, "ok")]
    assert all(runs_store.get_run(db, o.run_id)["status"] == "finished" for o in outcomes)


async def test_resume_runs_only_what_each_slot_lacks(tmp_path: Path) -> None:
    db = open_database(tmp_path / "station.db")
    svc = await build_sim_station(db, short_profile(), "navigation", 1, 20.0,
                                  sample_rate_hz=200.0, slots=2)
    await svc.start()
    done = asyncio.Event()

    async def watch() -> None:
        async for e in svc.subscribe():
            if e.kind == "sequence" and e.data.get("key") == "s1" and \
                    e.data.get("state") == "moving":
                done.set()

    watcher = asyncio.create_task(watch())
    first = await svc.start_fixture_run(["A", "B"], "tester")
    await asyncio.wait_for(done.wait(), 120)
    ids = list(svc.current.run_ids)
    await svc.stop()  # the station stops mid-run: both runs are left interrupted
    watcher.cancel()
    assert [runs_store.get_run(db, i)["status"] for i in ids] == ["interrupted"] * 2
    # Slot 2's first sequence is not complete (as if its data had failed the checks).
    with db.write() as conn:
        conn.execute("UPDATE sequence_results SET status = 'failed', failure_reason = "
                     "'test' WHERE run_id = ? AND seq_key = 's0'", (ids[1],))

    svc = await build_sim_station(db, short_profile(), "navigation", 1, 20.0,
                                  sample_rate_hz=200.0, slots=2)
    await svc.start()
    try:
        await svc.resume(first, "tester")
        outcomes = await asyncio.wait_for(svc.wait_all(), 150)
    finally:
        await svc.stop()
    assert [o.run_id for o in outcomes] == ids
    assert all(o.resumed for o in outcomes)
    assert [runs_store.get_run(db, i)["status"] for i in ids] == ["finished"] * 2
    a = attempts(db, ids[0])
    assert [x for x in a if x[0] == "s0"] == [("s0", 1, "ok")]  # kept, not run again
    assert ("s1", 1, "ok") in a or ("s1", 2, "ok") in a
    b = attempts(db, ids[1])
    assert ("s0", 2, "ok") in b  # run again for slot 2 only
    assert raw_store.chunk_count(db, ids[1]) > 0


def test_slots_config(tmp_path: Path) -> None:
    base = {"station": {"name": "s"}, "site": {"latitude_deg": 45.0},
            "fixture": {"host": "127.0.0.1"}}
    cfg = station_config_from_dict({**base, "slots": [
        {"port": "/dev/ttyUSB0"}, {"port": "/dev/ttyUSB1", "sample_rate_hz": 500.0}]},
        base_dir=tmp_path)
    assert [s.port for s in cfg.slots] == ["/dev/ttyUSB0", "/dev/ttyUSB1"]
    assert cfg.imu is cfg.slots[0] and cfg.slots[1].sample_rate_hz == 500.0
    one = station_config_from_dict({**base, "imu": {"port": "/dev/ttyUSB0"}},
                                   base_dir=tmp_path)
    assert len(one.slots) == 1 and one.slots[0] is one.imu
    with pytest.raises(ConfigError, match=r"slots\[2\].port.*already the port of slot 1"):
        station_config_from_dict({**base, "slots": [{"port": "/dev/a"}, {"port": "/dev/a"}]})
    with pytest.raises(ConfigError, match="lists no slot"):
        station_config_from_dict({**base, "slots": []})
    with pytest.raises(ConfigError, match=r"both \[imu\] and \[\[slots\]\]"):
        station_config_from_dict({**base, "imu": {"port": "/dev/a"},
                                  "slots": [{"port": "/dev/b"}]})
    with pytest.raises(ConfigError, match=r"'slots\[1\]'"):
        station_config_from_dict({**base, "slots": [{"port": "/dev/a", "codec": "nope"}]})
    with pytest.raises(ConfigError, match="'imu' is missing"):
        station_config_from_dict(base)


async def test_serials_must_match_the_slots(tmp_path: Path) -> None:
    db = open_database(tmp_path / "station.db")
    svc = await build_sim_station(db, short_profile(), "navigation", 1, 20.0,
                                  sample_rate_hz=200.0, slots=2)
    await svc.start()
    try:
        with pytest.raises(ValueError, match="3 serial numbers for the fixture's 2 slots"):
            await svc.start_fixture_run(["A", "B", "C"], "tester")
        with pytest.raises(ValueError, match="no serial number"):
            await svc.start_fixture_run([None, " "], "tester")
        with pytest.raises(ValueError, match="A is scanned for two slots"):
            await svc.start_fixture_run(["A", "A"], "tester")
    finally:
        await svc.stop()
    assert runs_store.list_runs(db) == []
