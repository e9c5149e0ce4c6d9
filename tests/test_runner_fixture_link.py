"""The station's runs through the simulated fixture's real-fixture behaviours (issue 15):
a transient error that outlasts the retries, and the minimal map with an idle watchdog
that tripped before the run. The short two-sequence profile of test_runner_faults.py."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from station.runner.service import StationService
from station.runner.sim import build_sim_station
from station.sim.fixture_server import SimFixtureConfig
from station.store.db import open_database
from tests.test_runner_faults import assert_aborted, run_with_fault, short_profile

pytestmark = pytest.mark.timeout(120)


async def test_exhausted_retries_abort_the_run_naming_the_real_failure(tmp_path: Path) -> None:
    async def inject(svc: StationService) -> None:
        # Every status read answered "device busy" from now on, more than the retries.
        svc.sim.fixture_server.inject_exception(6, count=50, function=3)

    _, db, outcome, moving = await run_with_fault(tmp_path, inject, "rotating")
    assert_aborted(db, outcome, moving, "fixture", "Modbus exception 6 (device busy)")
    reason = outcome.reasons[0]
    assert "4 attempts over" in reason and "register map" not in reason
    retries = db.query("SELECT message, level FROM events WHERE run_id = ? AND kind = "
                       "'fixture' AND message LIKE '%retry%'", (outcome.run_id,))
    assert [r["message"].split("; ")[-1] for r in retries][:3] == [
        "retry 1 of 3 in 0.05 s", "retry 2 of 3 in 0.1 s", "retry 3 of 3 in 0.2 s"]
    assert {r["level"] for r in retries} == {"warning"}


async def test_a_run_on_the_minimal_map_after_the_idle_watchdog_tripped(tmp_path: Path) -> None:
    db = open_database(tmp_path / "station.db")
    svc = await build_sim_station(
        db, short_profile(), "navigation", 1, 50.0, sample_rate_hz=200.0,
        fixture_config=SimFixtureConfig(reject_registers=False, idle_watchdog=True))
    await svc.start()
    try:
        assert svc.fixture.identity.reject_registers == {"inner": False, "outer": False}
        # The station's heartbeat stalls between runs: the idle watchdog trips (50 s of
        # fixture time at 50x) and latches fault 30.
        await svc.fixture.stop_heartbeat()
        await asyncio.sleep(1.5)
        before = (await svc.fixture.status()).watchdog_tripped
        svc.fixture.start_heartbeat()
        rid = await svc.start_run("SN-MIN", "tester")
        outcome = await asyncio.wait_for(svc.wait(rid), 90)
        after = (await svc.fixture.status()).watchdog_tripped
    finally:
        await svc.stop()
    assert before == ("inner", "outer")
    assert outcome.outcome != "ABORTED", outcome.reasons  # the run cleared it at its start
    assert after == ()
    assert len(db.query("SELECT 1 FROM sequence_results WHERE run_id = ? AND status = 'ok'",
                        (rid,))) == 2
