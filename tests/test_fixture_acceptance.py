"""Issue 15 acceptance: a whole calibration against a fixture that rings, has an idle
watchdog and answers one Modbus exception 4 mid-run, PASS with every parameter within
the noise.

Twice: through our simulated fixture with those options, and through a fixture written
for the tests from docs/fixture-register-map.md alone (tests/doc_fixture_device.py: plain
asyncio Modbus TCP), so the result does not rest on our simulator sharing the client's
assumptions. The 11-sequence profile (1a 2a 3a 6 7 8 9 10 11 12 13) with 3 s windows, a
navigation-grade unit with noise, at 200 Hz and 50 times real time.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from station.config import load_profile, profile_with
from station.fixture.interface import FixtureStatus
from station.runner.sim import build_sim_station
from station.sim.fixture_server import InjectedException, SimFixtureConfig
from station.sim.servo import RingSpec
from station.srt.params import PARAM_NAMES
from station.store.db import open_database
from tests.doc_fixture_device import DocFixtureDevice

pytestmark = [pytest.mark.slow, pytest.mark.timeout(180)]

ORDER = ["1a", "2a", "3a", "6", "7", "8", "9", "10", "11", "12", "13"]
MID_RUN_S = 150.0  # fixture time: homing and the first sequences are done by then
# |estimate - truth| / sigma of each parameter, and their rms. With honest sigmas the
# largest of 24 is above 5 once in 70,000 runs; on this shared machine at 50x the worst
# of 24 was measured at 2-3.5, once 4.9 (timing under load, also without ring or retry:
# reported to the lead). A window taken while the servo rings, or a command executed
# twice, would be tens of sigma off.
Z_MAX = 5.0
Z_RMS_MAX = 2.0


async def calibrate(tmp_path: Path, **kw) -> tuple[object, object, list[dict], int]:
    profile = profile_with(load_profile(), **{"sequences.order": ORDER,
                                              "windows.length_s": 3.0})
    db = open_database(tmp_path / "station.db")
    svc = await build_sim_station(db, profile, "navigation", 3, 50.0, sample_rate_hz=200.0, **kw)
    await svc.start()
    settling = 0
    status = svc.fixture.status

    async def watched() -> FixtureStatus:  # count statuses in the settle phase
        nonlocal settling
        st = await status()
        settling += sum(not a.moving and not a.in_position and a.homed and
                        abs(a.pos_err_deg) > 0.005 for a in (st.inner, st.outer))
        return st

    svc.fixture.status = watched  # type: ignore[method-assign]
    try:
        rid = await svc.start_run("SN-RING", "tester")
        outcome = await svc.wait(rid)
        events = [dict(e) for e in db.query(
            "SELECT kind, level, message, data FROM events WHERE run_id = ?", (rid,))]
    finally:
        await svc.stop()
    return outcome, svc, events, settling


def assert_within_noise(outcome, svc) -> None:
    assert outcome.outcome == "PASS", outcome.reasons
    r, truth = outcome.result, svc.sim.truth["errors"]
    z = {n: (r["errors"][n] - truth[n]) / r["sigma"][n] for n in PARAM_NAMES}
    worst = max(z, key=lambda n: abs(z[n]))
    assert abs(z[worst]) < Z_MAX, f"{worst} is {z[worst]:.1f} sigma off the truth"
    rms = (sum(v * v for v in z.values()) / len(z)) ** 0.5
    assert rms < Z_RMS_MAX, f"rms of error/sigma {rms:.2f}"
    print(f"\nworst {worst} {z[worst]:+.2f} sigma, rms {rms:.2f}")


def retries(events: list[dict]) -> list[dict]:
    return [e for e in events if e["kind"] == "fixture" and "retry 1 of 3" in e["message"]]


async def test_calibration_through_our_simulator_with_ring_idle_watchdog_and_exception(
        tmp_path: Path) -> None:
    cfg = SimFixtureConfig(ring=RingSpec(amplitude_deg=0.025, frequency_hz=2.0,
                                         damping_ratio=0.1),
                           idle_watchdog=True,
                           exceptions=[InjectedException(4, at_time_s=MID_RUN_S)])
    outcome, svc, events, settling = await calibrate(tmp_path, fixture_config=cfg)
    assert_within_noise(outcome, svc)
    sent = svc.sim.fixture_server.exceptions_sent
    assert len(sent) == 1 and sent[0][3] == 4
    (retry,) = retries(events)
    assert "Modbus exception 4 (device failure)" in retry["message"]
    assert retry["level"] == "warning"
    assert settling > 0, "no move was seen ringing in its settle phase"
    assert not any("fault 30" in e["message"] for e in events)


async def test_calibration_through_a_fixture_written_from_the_document(tmp_path: Path) -> None:
    devices: list[DocFixtureDevice] = []

    def device(truth, now):
        devices.append(DocFixtureDevice(truth, now, exception_at_s=MID_RUN_S))
        return devices[0]

    outcome, svc, events, settling = await calibrate(tmp_path, fixture_device=device)
    assert_within_noise(outcome, svc)
    (dev,) = devices
    assert len(dev.exceptions_sent) == 1 and dev.exceptions_sent[0][2] == 4
    assert len(retries(events)) == 1
    assert settling > 0, "no move was seen ringing in its settle phase"
    # The idle watchdog was armed by the station (at 50x: 50 s of fixture time) and may
    # have tripped before the first or after the last heartbeat, never in between.
    assert dev.hb_timeout_ms == 50000 and dev.first_heartbeat_at is not None
    assert not [t for t in dev.watchdog_trips
                if dev.first_heartbeat_at < t < dev.last_heartbeat_at]  # type: ignore[operator]
