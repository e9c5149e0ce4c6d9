"""The fixture client against what real fixtures do: a ringing servo, transient Modbus
errors, the minimal register map, an idle watchdog (issue 15 items 2-4).

Each behaviour is an option of the simulated fixture (real pymodbus TCP on loopback).
"""

from __future__ import annotations

import asyncio
import math
import time

import pytest

from station.fixture import registers as R
from station.fixture.client import ModbusFixture
from station.fixture.errors import (
    FixtureCommandRejected,
    FixtureModbusException,
    FixturePositionError,
    FixtureStopped,
    FixtureTimeout,
)
from station.fixture.interface import AxisStatus, LinkEvent
from station.fixture.registers import AxisReg
from station.fixture.settings import FixtureSettings
from station.fixture.settle import SettleRules, judge_final, judge_standing, where_text
from station.sim.clock import SimClock
from station.sim.fixture_server import InjectedException, SimFixtureConfig, SimulatedFixture
from station.sim.physics.axis import Axis
from station.sim.physics.fixture_model import FixtureTruth
from station.sim.servo import RingSpec

pytestmark = pytest.mark.timeout(60)

SPEED = 50.0
VEL, ACC = 30.0, 60.0
RING = RingSpec(amplitude_deg=0.025, frequency_hz=2.0, damping_ratio=0.1)


def settings(port: int, **over: object) -> FixtureSettings:
    base: dict[str, object] = dict(
        port=port, request_timeout_s=0.3, retries=3, retry_backoff_s=0.01,
        connect_timeout_s=1.0, poll_interval_s=0.005, heartbeat_period_s=0.02,
        heartbeat_timeout_ms=60000, in_position_tol_deg=0.01,
    )  # fmt: skip
    base.update(over)
    return FixtureSettings.from_dict(base)


class Session:
    """A simulated fixture and a connected client that records its link events."""

    def __init__(self, cfg: SimFixtureConfig | None = None, speed: float = SPEED,
                 inner: float = 0.0, **over: object) -> None:
        self.truth = FixtureTruth(inner=Axis(inner), outer=Axis(0.0))
        self.sim = SimulatedFixture(self.truth, SimClock(speed).now, cfg)
        self.over = over
        self.events: list[LinkEvent] = []

    async def __aenter__(self) -> Session:
        await self.sim.start()
        self.fx = ModbusFixture(settings(self.sim.port, **self.over), self.events.append)
        await self.fx.connect()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.fx.close()
        await self.sim.stop()


# -- ringing servo ----------------------------------------------------------------------


async def test_ringing_servo_moves_complete_on_in_position():
    async with Session(SimFixtureConfig(ring=RING), inner=12.5) as s:
        fx = s.fx
        await fx.enable()
        await fx.home(timeout_s=10)
        seen_ringing = False
        for target in (90.0, -45.0, 720.0):
            await fx.move_absolute("inner", target, VEL, ACC)
            while True:
                st = await fx.status()
                a = st.inner
                # The settle phase the old client took for a stopped move.
                if not a.moving and not a.in_position and abs(a.pos_err_deg) > 0.01:
                    seen_ringing = True
                if a.in_position:
                    break
                await asyncio.sleep(0.002)
            assert abs(a.pos_err_deg) < 0.01 and abs(a.act_pos_deg - target) < 0.01
        await fx.move_relative("outer", 360.0, VEL, ACC)
        st = await fx.wait_in_position("outer", timeout_s=10)
        assert abs(st.outer.act_pos_deg - 360.0) < 0.01
    assert seen_ringing, "the servo never rang with MOVING clear: the test shows nothing"
    # The ring is physical: the truth the IMU sees rings too.
    assert s.truth.inner.__class__.__name__ == "RingingAxis"


async def test_ring_beyond_the_settle_timeout_fails_with_a_signed_error():
    # Real time, a slow ring (0.5 Hz: the first second is the overshoot, the second the
    # swing back), a settle timeout far shorter than its decay.
    slow = RingSpec(amplitude_deg=0.05, frequency_hz=0.5, damping_ratio=0.05)
    async with Session(SimFixtureConfig(ring=slow), speed=1.0,
                       settle_timeout_s=0.1, heartbeat_timeout_ms=0) as s:
        fx = s.fx
        await fx.enable()
        await fx.home(timeout_s=5)  # standing at the index already: no move, no ring
        await fx.move_relative("inner", 1.0, 10.0, 100.0)
        with pytest.raises(FixturePositionError) as over:
            await fx.wait_in_position("inner", timeout_s=5)
        assert over.value.overshoot is True and over.value.error_deg < 0
        assert "inner axis overshot its target by 0.0" in str(over.value)
        assert "did not settle in position within 0.1 s" in str(over.value)
        # Past the first half period the ring swings back short of the target (the outer
        # axis: the inner one still rings from its first move).
        fx.rules = SettleRules(fx.rules.tol_deg, fx.rules.band_deg, 1.2)
        await fx.move_relative("outer", -1.0, 10.0, 100.0)
        with pytest.raises(FixturePositionError) as short:
            await fx.wait_in_position("outer", timeout_s=5)
        assert short.value.overshoot is False and short.value.error_deg < 0
        assert "outer axis stopped 0.0" in str(short.value)
        assert "short of its target -1.0000 deg" in str(short.value)


def _standing(err: float, pos: float = 10.0) -> AxisStatus:
    return AxisStatus("inner", True, True, False, False, True, False, False, False, False,
                      False, 0, "", pos, 0.0, err, 1, 0)


def test_position_errors_are_signed_by_the_direction_of_travel():
    rules = SettleRules(tol_deg=0.01, band_deg=0.5, timeout_s=1.0)
    # Homing down from +12.5 deg to 0, standing at +0.0209: short; at -0.0209: past it.
    assert where_text(_standing(-0.0209, 0.0209), -1.0).startswith(
        "inner axis stopped 0.0209 deg short of its target 0.0000 deg (at 0.0209 deg)")
    assert where_text(_standing(0.0209, -0.0209), -1.0).startswith(
        "inner axis overshot its target by 0.0209 deg, 0.0000 deg")
    # Moving up the same errors read the other way round.
    assert "short" in where_text(_standing(0.0209, -0.0209), 1.0)
    assert "overshot" in where_text(_standing(-0.0209, 0.0209), 1.0)
    assert "above its target" in where_text(_standing(-0.0209, 0.0209), None)
    judge_final(_standing(0.009), 1.0, rules)  # within tolerance
    with pytest.raises(FixturePositionError, match="more than the station's tolerance"):
        judge_final(_standing(-0.02), 1.0, rules)
    assert judge_standing(_standing(0.02), 1.0, 0.5, rules) is False  # may still settle
    assert judge_standing(_standing(0.005), 1.0, 1.5, rules) is True  # settled, no bit
    with pytest.raises(FixturePositionError):
        judge_standing(_standing(0.02), 1.0, 1.5, rules)
    with pytest.raises(FixtureStopped, match="short of its target"):
        judge_standing(_standing(2.0), 1.0, 0.0, rules)  # a stop, not a ring


# -- transient link errors --------------------------------------------------------------


async def test_transient_exceptions_are_retried_and_reported():
    async with Session() as s:
        for code in (4, 5, 6):
            s.sim.inject_exception(code)
            st = await s.fx.status()
            assert st.device_id == R.DEVICE_ID
        assert [e.kind for e in s.events] == ["retry"] * 3
        assert [e.data["modbus_exception"] for e in s.events] == [4, 5, 6]
        assert "Modbus exception 4 (device failure)" in s.events[0].message
        assert "retry 1 of 3" in s.events[0].message
        assert s.fx.link.retried == 3 and len(s.sim.exceptions_sent) == 3


async def test_exhausted_retries_name_the_real_failure():
    async with Session() as s:
        s.sim.inject_exception(6, count=10, function=3)  # reads only, not the heartbeat
        t0 = time.monotonic()
        with pytest.raises(FixtureModbusException) as e:
            await s.fx.status()
        msg = str(e.value)
        assert "Modbus exception 6 (device busy)" in msg and "4 attempts over" in msg
        assert "only the station talks to it" in msg
        assert "register map" not in msg  # that advice is for exception 2
        assert len(s.events) == 3 and time.monotonic() - t0 < 2.0
        s.sim._injected.clear()
        assert (await s.fx.status()).device_id == R.DEVICE_ID  # the link is still good


async def test_illegal_address_is_not_retried():
    async with Session() as s:
        s.sim.inject_exception(2)
        with pytest.raises(FixtureModbusException) as e:
            await s.fx.status()
        assert e.value.code == 2 and "register map settings" in str(e.value)
        assert s.events == []


async def test_a_timeout_is_retried():
    async with Session() as s:
        s.sim.inject_exception(at_request=s.sim.requests + 1, delay_s=0.5)
        st = await s.fx.status()
        assert st.device_id == R.DEVICE_ID
        assert s.events and s.events[0].data["error"] == "no answer"


@pytest.mark.parametrize("acted", [False, True], ids=["lost-request", "lost-answer"])
async def test_a_command_is_executed_once_whatever_the_failure(acted: bool):
    # Exception 4 to the CONTROL write of a relative move: the controller either did not
    # act, or acted and then failed to answer. Either way the axis moves exactly once.
    async with Session() as s:
        fx = s.fx
        await fx.enable()
        await fx.home(timeout_s=5)
        control = fx.axis_address("inner", AxisReg.CONTROL)
        s.sim.inject_exception(4, at_request=0, function=6, address=control, acted=acted)
        executed = s.sim.axes["inner"].executed
        await fx.move_relative("inner", 10.0, VEL, ACC)
        st = await fx.wait_in_position("inner", timeout_s=5)
        assert abs(st.inner.act_pos_deg - 10.0) < 0.01
        assert s.sim.axes["inner"].executed == executed + 1
        assert len(s.sim.exceptions_sent) == 1 and len(s.events) == 1
        await asyncio.sleep(0.05)
        assert abs((await fx.status()).inner.act_pos_deg - 10.0) < 0.01  # no second move


async def test_heartbeat_survives_a_transient_error():
    async with Session() as s:
        hb = R.global_address(R.GlobalReg.HEARTBEAT)
        s.sim.inject_exception(4, at_request=0, function=6, address=hb, count=2)
        await asyncio.sleep(0.2)
        before = (await s.fx.status()).heartbeat
        await asyncio.sleep(0.1)
        assert (await s.fx.status()).heartbeat != before
        assert sum(e.data["what"] == "write HEARTBEAT" for e in s.events) == 2


# -- minimal map, idle watchdog ---------------------------------------------------------


async def test_minimal_map_works_and_explains_refusals_from_status():
    async with Session(SimFixtureConfig(reject_registers=False), ack_timeout_s=0.2) as s:
        fx = s.fx
        assert fx.identity is not None and fx.identity.reject_registers == {
            "inner": False, "outer": False}
        t0 = time.monotonic()
        with pytest.raises(FixtureCommandRejected) as e:
            await fx.move_relative("inner", 10.0, VEL, ACC)
        assert e.value.code == R.REJECT_NOT_ENABLED
        assert "no CMD_REJECT registers" in str(e.value) and "enable the fixture" in str(e.value)
        assert 0.2 <= time.monotonic() - t0 < 2.0
        await fx.enable()
        with pytest.raises(FixtureCommandRejected, match="not homed"):
            await fx.move_absolute("inner", 10.0, VEL, ACC)
        await fx.home(timeout_s=5)
        await fx.move_absolute("inner", 10.0, VEL, ACC)
        st = await fx.wait_in_position("inner", timeout_s=5)
        assert abs(st.inner.act_pos_deg - 10.0) < 0.01


async def test_idle_watchdog_trips_without_motion_and_latches():
    cfg = SimFixtureConfig(idle_watchdog=True)
    # 2 s of fixture time is 0.4 s of wall time at speed 5: a heartbeat every 0.1 s keeps
    # the watchdog fed even on a loaded machine, until the station stops it.
    async with Session(cfg, speed=5.0, heartbeat_timeout_ms=2000) as s:
        await s.fx.enable()
        await s.fx.stop_heartbeat()
        deadline = time.monotonic() + 10.0
        while (st := await s.fx.status()).watchdog_tripped != ("inner", "outer"):
            assert time.monotonic() < deadline, f"the idle watchdog never tripped: {st}"
            await asyncio.sleep(0.05)
        assert not st.inner.moving and not st.inner.enabled
        s.fx.start_heartbeat()
        await asyncio.sleep(0.05)
        assert (await s.fx.status()).watchdog_tripped == ("inner", "outer")  # latched
        await s.fx.fault_reset()
        await s.fx.enable()
        assert (await s.fx.status()).watchdog_tripped == ()


async def test_injected_exceptions_by_fixture_time():
    cfg = SimFixtureConfig(exceptions=[InjectedException(4, at_time_s=0.0)])
    async with Session(cfg) as s:
        assert len(s.sim.exceptions_sent) == 1  # the first request of connect, retried
        assert s.events[0].data["what"] == "read the global block"
        assert math.isfinite((await s.fx.status()).inner.act_pos_deg)


async def test_a_stopped_move_is_not_mistaken_for_settling():
    async with Session(SimFixtureConfig(ring=RING)) as s:
        fx = s.fx
        await fx.enable()
        await fx.home(timeout_s=5)
        await fx.move_absolute("inner", 3600.0, VEL, ACC)
        await asyncio.sleep(0.1)
        await fx.stop("inner")
        t0 = time.monotonic()
        with pytest.raises(FixtureStopped, match=r"stopped \d+\.\d+ deg short of its target"):
            await fx.wait_in_position("inner", timeout_s=5)
        assert time.monotonic() - t0 < fx.settings.settle_timeout_s  # at once


async def test_motion_timeout_still_applies():
    async with Session(speed=1.0) as s:
        fx = s.fx
        await fx.enable()
        await fx.home(timeout_s=5)
        await fx.move_relative("inner", 90.0, 10.0, 100.0)
        with pytest.raises(FixtureTimeout, match="still moving"):
            await fx.wait_in_position("inner", timeout_s=0.2)
        await fx.stop()
