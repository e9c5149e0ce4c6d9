"""The Modbus fixture client against the simulated fixture, over real TCP on loopback.

The simulator runs SPEED times faster than the wall clock, so a 360 deg move at 30 deg/s
(12.5 s of fixture time with the ramps) takes about 0.25 s. Angles are checked against the
client's in-position tolerance; the axis model arrives exactly at its target, and f32
register encoding keeps angles of a few turns to better than 1e-4 deg.
"""

from __future__ import annotations

import asyncio
import socket
import time

import pytest
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from station.fixture.client import ModbusFixture
from station.fixture.errors import (
    FixtureCommandRejected,
    FixtureConnectionError,
    FixtureEstop,
    FixtureFault,
    FixtureProtocolError,
    FixtureStopped,
    FixtureTimeout,
)
from station.fixture.settings import FixtureSettings
from station.sim.clock import SimClock
from station.sim.fixture_server import SimFixtureConfig, SimulatedFixture
from station.sim.physics.axis import Axis
from station.sim.physics.fixture_model import FixtureTruth

SPEED = 50.0
TOL = 0.01  # deg, the client's in-position tolerance
VEL, ACC = 30.0, 60.0

pytestmark = pytest.mark.timeout(60)


def client_settings(port: int, **over: object) -> FixtureSettings:
    base: dict[str, object] = dict(
        port=port,
        request_timeout_s=0.5,
        retries=0,
        connect_timeout_s=1.0,
        poll_interval_s=0.01,
        heartbeat_period_s=0.02,
        # fixture time: 60 s at SPEED 50 = 1.2 s of wall time, 60 heartbeat periods, so a
        # busy machine stalling this process does not trip the watchdog
        heartbeat_timeout_ms=60000,
        in_position_tol_deg=TOL,
    )
    base.update(over)
    return FixtureSettings.from_dict(base)


async def start_sim(config: SimFixtureConfig | None = None) -> SimulatedFixture:
    truth = FixtureTruth(inner=Axis(initial_deg=12.5), outer=Axis(initial_deg=-33.0))
    return await SimulatedFixture(truth, SimClock(SPEED).now, config).start()


@pytest.fixture
async def sim():
    s = await start_sim()
    yield s
    await s.stop()


@pytest.fixture
async def fx(sim):
    f = ModbusFixture(client_settings(sim.port))
    await f.connect()
    yield f
    await f.close()


@pytest.fixture
async def ready(fx):
    await fx.enable()
    await fx.home(timeout_s=5)
    return fx


async def test_home_sets_homed_and_zero(fx):
    st = await fx.status()
    assert st.inner.ready and not st.inner.enabled and not st.inner.homed
    assert st.inner.act_pos_deg == pytest.approx(12.5)
    assert st.device_id == 0x5352 and st.firmware_version == "1.0"
    assert st.heartbeat_timeout_ms == 60000
    await fx.enable()
    await fx.home(timeout_s=5)
    st = await fx.status()
    for a in (st.inner, st.outer):
        assert a.enabled and a.homed and a.in_position and not a.moving
        assert abs(a.act_pos_deg) < TOL


async def test_home_goes_to_the_nearest_whole_turn_and_zeroes_the_encoder():
    truth = FixtureTruth(inner=Axis(initial_deg=1090.0), outer=Axis(initial_deg=-200.0))
    async with SimulatedFixture(truth, SimClock(SPEED).now) as sim:
        fx = ModbusFixture(client_settings(sim.port))
        await fx.connect()
        try:
            assert (await fx.status()).inner.act_pos_deg == pytest.approx(1090.0)
            await fx.enable()
            await fx.home(timeout_s=5)
            st = await fx.status()
            assert abs(st.inner.act_pos_deg) < TOL and abs(st.outer.act_pos_deg) < TOL
            await fx.move_absolute("inner", 90.0, VEL, ACC)
            await fx.move_relative("outer", -30.0, VEL, ACC)
            st = await fx.wait_in_position("both", timeout_s=5)
            assert abs(st.inner.act_pos_deg - 90.0) < TOL
            assert abs(st.outer.act_pos_deg + 30.0) < TOL
        finally:
            await fx.close()
    # The model turned 10 deg back to 1080 (3 turns, the same attitude as 0), then 90.
    t = sim.now()
    assert truth.inner.state(t).pos_deg == pytest.approx(1170.0, abs=1e-9)
    assert truth.outer.state(t).pos_deg == pytest.approx(-390.0, abs=1e-9)


async def test_moves_both_axes_to_commanded_angles(ready):
    await ready.move_absolute("inner", 720.0, VEL, ACC)
    await ready.move_absolute("outer", -90.0, VEL, ACC, dec=120.0)
    st = await ready.status()
    # Accepted means the fixture already works on the new target.
    assert st.inner.moving and not st.inner.in_position and st.inner.enabled
    assert st.outer.moving and not st.outer.in_position
    assert st.inner.pos_err_deg > 300.0
    st = await ready.wait_in_position("both", timeout_s=10)
    assert abs(st.inner.act_pos_deg - 720.0) < TOL
    assert abs(st.outer.act_pos_deg + 90.0) < TOL
    assert st.inner.in_position and st.outer.in_position
    assert not st.inner.moving and st.inner.act_vel_dps == 0.0


async def test_status_shows_moving_until_in_position(ready, sim):
    await ready.move_absolute("outer", 180.0, VEL, ACC)
    seen_moving = False
    while True:
        st = await ready.status()
        o = st.outer
        assert not (o.moving and o.in_position)
        if o.moving:
            seen_moving = True
            assert 0.0 < o.act_vel_dps <= VEL + 1e-3
        if o.in_position:
            break
        await asyncio.sleep(0.01)
    assert seen_moving and abs(o.act_pos_deg - 180.0) < TOL


async def test_relative_moves_accumulate_without_drift(ready):
    for _ in range(4):
        await ready.move_relative("inner", 90.0, 90.0, 360.0)
        await ready.wait_in_position("inner", timeout_s=5)
    await ready.move_relative("inner", -450.0, 90.0, 360.0)
    st = await ready.wait_in_position("inner", timeout_s=5)
    assert abs(st.inner.act_pos_deg + 90.0) < TOL


async def test_rate_mode_then_stop(ready):
    await ready.run_rate("outer", -20.0, 40.0)
    st = await ready.wait_at_rate("outer", timeout_s=5)
    assert st.outer.at_rate and st.outer.moving and not st.outer.in_position
    assert st.outer.act_vel_dps == pytest.approx(-20.0, abs=1e-3)
    assert st.outer.pos_err_deg == 0.0
    p1 = st.outer.act_pos_deg
    await asyncio.sleep(0.1)  # 5 s of fixture time at 20 deg/s: ~100 deg more
    p2 = (await ready.status()).outer.act_pos_deg
    assert p2 < p1 - 50.0
    await ready.stop("outer")
    st = await ready.wait_standstill("outer", timeout_s=5)
    assert st.outer.act_vel_dps == 0.0 and not st.outer.at_rate and not st.outer.moving
    assert not st.outer.in_position  # a rate has no target to be in position at


async def test_stop_on_command_halts_short_of_target(ready):
    await ready.move_absolute("inner", 3600.0, VEL, ACC)
    await asyncio.sleep(0.1)
    await ready.stop()
    st = await ready.wait_standstill(timeout_s=5)
    assert 10.0 < st.inner.act_pos_deg < 3000.0
    # The target was abandoned: not in position, and POS_ERR says how far short.
    assert not st.inner.in_position and st.inner.act_vel_dps == 0.0
    assert st.inner.pos_err_deg == pytest.approx(3600.0 - st.inner.act_pos_deg, abs=1e-3)
    assert st.outer.in_position  # it was standing at its target and stays there
    with pytest.raises(FixtureStopped, match="short of its target"):
        await ready.wait_in_position("inner", timeout_s=5)
    await asyncio.sleep(0.05)
    assert (await ready.status()).inner.act_pos_deg == st.inner.act_pos_deg
    # A relative move after a stop starts from where the axis stands.
    await ready.move_relative("inner", 10.0, VEL, ACC)
    st2 = await ready.wait_in_position("inner", timeout_s=5)
    assert abs(st2.inner.act_pos_deg - (st.inner.act_pos_deg + 10.0)) < TOL


async def test_heartbeat_stall_stops_the_axes(ready, sim):
    await ready.run_rate("inner", 30.0, 60.0)
    await ready.wait_at_rate("inner", timeout_s=5)
    await ready.stop_heartbeat()
    # The watchdog trips after 60 s of fixture time, 1.2 s of wall time; the wait
    # would time out after 10 s if it did not.
    with pytest.raises(FixtureFault) as e:
        await ready.wait_in_position("inner", timeout_s=10)
    assert e.value.code == 30 and "heartbeat lost" in str(e.value)
    await asyncio.sleep(0.1)
    st = await ready.status()
    assert not st.inner.moving and not st.outer.moving
    assert st.inner.fault and st.outer.fault and not st.inner.enabled
    # Recovery: heartbeat back, reset, enable, move again.
    ready.start_heartbeat()
    await ready.fault_reset()
    await ready.enable()
    await ready.move_absolute("inner", 0.0, 90.0, 360.0)
    st = await ready.wait_in_position("inner", timeout_s=5)
    assert abs(st.inner.act_pos_deg) < TOL and not st.inner.fault


async def test_estop_sets_bit_and_raises(ready, sim):
    await ready.move_absolute("outer", 3600.0, VEL, ACC)
    await asyncio.sleep(0.05)
    sim.set_estop(True)
    with pytest.raises(FixtureEstop) as e:
        await ready.wait_in_position("outer", timeout_s=5)
    assert "emergency stop pressed" in str(e.value)
    st = await ready.status()
    assert st.estop and st.outer.estop and st.inner.estop
    assert not st.outer.enabled and not st.outer.ready
    with pytest.raises(FixtureEstop):
        await ready.enable("outer")
    sim.set_estop(False)
    # The axis was moving: it latched fault 31 and must be reset, then enabled.
    with pytest.raises(FixtureFault) as f:
        await ready.enable("outer")
    assert f.value.code == 31
    await ready.fault_reset()
    await ready.enable()
    await ready.move_absolute("outer", 10.0, VEL, ACC)
    st = await ready.wait_in_position("outer", timeout_s=5)
    assert abs(st.outer.act_pos_deg - 10.0) < TOL


async def test_door_open_is_named(ready, sim):
    sim.set_estop(False, door_open=True)
    with pytest.raises(FixtureEstop) as e:
        await ready.wait_in_position("inner", timeout_s=1)
    assert "door open" in str(e.value) and e.value.door_open
    sim.set_estop(False)


async def test_injected_fault_gives_operator_text_and_reset_clears_it(ready, sim):
    await ready.move_absolute("outer", 180.0, VEL, ACC)
    await asyncio.sleep(0.03)
    sim.inject_fault("outer", 12)
    with pytest.raises(FixtureFault) as e:
        await ready.wait_in_position("both", timeout_s=5)
    assert str(e.value) == (
        "outer axis fault 12: following error; press reset on the fixture, then retry"
    )
    st = await ready.status()
    assert st.outer.fault and st.outer.fault_code == 12 and st.outer.fault_text == "following error"
    with pytest.raises(FixtureFault):
        await ready.move_absolute("outer", 0.0, VEL, ACC)
    await ready.fault_reset("outer")
    st = await ready.status()
    assert not st.outer.fault and st.outer.fault_code == 0 and st.outer.ready
    await ready.enable("outer")
    await ready.move_absolute("outer", 180.0, VEL, ACC)
    st = await ready.wait_in_position("outer", timeout_s=5)
    assert abs(st.outer.act_pos_deg - 180.0) < TOL


async def test_unknown_fault_code_is_still_explained(ready, sim):
    sim.inject_fault("inner", 999)
    with pytest.raises(FixtureFault, match="inner axis fault 999: unknown fault code 999"):
        await ready.wait_in_position("inner", timeout_s=1)


async def test_commands_refused_with_reason(fx):
    with pytest.raises(FixtureCommandRejected, match=r"inner axis refused .*not enabled"):
        await fx.move_relative("inner", 10.0, VEL, ACC)
    await fx.enable()
    with pytest.raises(FixtureCommandRejected, match="not homed; home the fixture first"):
        await fx.move_absolute("inner", 10.0, VEL, ACC)
    with pytest.raises(ValueError, match="must be > 0"):
        await fx.move_relative("inner", 10.0, 0.0, ACC)
    with pytest.raises(ValueError, match="takes one fixture axis"):
        await fx.move_relative("both", 10.0, VEL, ACC)
    # A refused command leaves the link usable.
    await fx.move_relative("inner", 10.0, VEL, ACC)
    st = await fx.wait_in_position("inner", timeout_s=5)
    assert abs(st.inner.act_pos_deg - 22.5) < TOL


async def test_software_stop_holds_motion(ready):
    await ready.run_rate("inner", 30.0, 60.0)
    await ready.set_sw_stop(True)
    with pytest.raises(FixtureStopped, match="software stop"):
        await ready.wait_in_position("inner", timeout_s=5)
    st = await ready.status()
    assert st.sw_stop
    with pytest.raises(FixtureCommandRejected, match="software stop active"):
        await ready.move_relative("outer", 5.0, VEL, ACC)
    await ready.set_sw_stop(False)
    await ready.move_relative("outer", 5.0, VEL, ACC)
    st = await ready.wait_in_position("outer", timeout_s=5)
    assert abs(st.outer.act_pos_deg - 5.0) < TOL
    assert not st.inner.moving and not st.inner.in_position  # stopped from its rate


async def test_soft_limits_fault_and_limit_bits():
    cfg = SimFixtureConfig(soft_limits={"inner": None, "outer": (-100.0, 100.0)})
    sim = await start_sim(cfg)
    fx = ModbusFixture(client_settings(sim.port))
    try:
        await fx.connect()
        await fx.enable()
        await fx.home(timeout_s=5)
        with pytest.raises(FixtureCommandRejected, match="outside the soft limits"):
            await fx.move_absolute("outer", 150.0, VEL, ACC)
        await fx.run_rate("outer", 60.0, 120.0)
        with pytest.raises(FixtureFault) as e:
            await fx.wait_in_position("outer", timeout_s=5)
        assert e.value.code == 20 and "soft limit +" in str(e.value)
        await asyncio.sleep(0.1)
        st = await fx.status()
        assert st.outer.limit_pos and not st.outer.limit_neg and not st.outer.moving
        assert st.outer.act_pos_deg >= 100.0
        await fx.fault_reset("outer")
        await fx.enable("outer")
        with pytest.raises(FixtureCommandRejected, match="outside the soft limits"):
            await fx.run_rate("outer", 10.0, 60.0)
        await fx.move_absolute("outer", 0.0, VEL, ACC)
        st = await fx.wait_in_position("outer", timeout_s=5)
        assert not st.outer.limit_pos and abs(st.outer.act_pos_deg) < TOL
    finally:
        await fx.close()
        await sim.stop()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def test_nothing_listening_is_a_fast_connection_error():
    fx = ModbusFixture(client_settings(free_port()))
    t0 = time.monotonic()
    with pytest.raises(FixtureConnectionError, match="cannot reach the fixture controller"):
        await fx.connect()
    assert time.monotonic() - t0 < 3.0  # not hanging: connect_timeout_s is 1 s


async def test_server_killed_mid_run_is_a_connection_error(ready, sim):
    await ready.move_absolute("inner", 3600.0, VEL, ACC)
    await sim.stop()
    t0 = time.monotonic()
    with pytest.raises(FixtureConnectionError, match=r"fixture controller at 127\.0\.0\.1"):
        await ready.wait_in_position("inner", timeout_s=10)
    assert time.monotonic() - t0 < 5.0  # at once, not after the 10 s wait


async def test_dropped_connection_then_reconnect(ready, sim):
    sim.drop_connections()
    await asyncio.sleep(0.05)
    with pytest.raises(FixtureConnectionError, match="lost the link"):
        await ready.status()
    await ready.connect()
    st = await ready.status()
    assert st.inner.homed  # the fixture kept its state; only the link was lost
    await ready.move_relative("inner", 30.0, VEL, ACC)
    await ready.wait_in_position("inner", timeout_s=5)


async def test_slow_responses_time_out(sim):
    fx = ModbusFixture(client_settings(sim.port, request_timeout_s=0.2))
    await fx.connect()
    try:
        sim.response_delay_s = 0.6
        with pytest.raises(FixtureTimeout, match=r"did not answer within 0.2 s"):
            await fx.status()
        sim.response_delay_s = 0.0
        await asyncio.sleep(0.8)  # the late answers arrive and are dropped
        # The heartbeat failed too: that is reported (once, if not already), then it
        # beats again, so a move is not stopped by the watchdog.
        reports = 0
        for _ in range(3):
            try:
                await fx.status()
                break
            except FixtureTimeout as e:
                assert "heartbeat to the fixture failed" in str(e)
                reports += 1
        assert reports <= 1
        hb = (await fx.status()).heartbeat
        await asyncio.sleep(0.1)
        assert (await fx.status()).heartbeat != hb
    finally:
        sim.response_delay_s = 0.0
        await fx.close()


async def test_modbus_exception_is_a_protocol_error_naming_the_cause(sim):
    # The outer block is configured where this fixture has no registers.
    fx = ModbusFixture(client_settings(sim.port, axis_bases={"inner": 0x000, "outer": 0x080}))
    with pytest.raises(FixtureProtocolError) as e:
        await fx.connect()
    assert "Modbus exception 2 (illegal data address)" in str(e.value)
    assert "axis bases" in str(e.value)


async def test_a_device_that_is_not_this_fixture_is_refused():
    # Some other Modbus device: registers where the global block should be, wrong identity.
    other = SimDevice(
        id=1, simdata=[SimData(0, count=0x110, values=0, datatype=DataType.REGISTERS)]
    )
    server = ModbusTcpServer(other, address=("127.0.0.1", 0))
    await server.serve_forever(background=True)
    try:
        port = server.transport.sockets[0].getsockname()[1]
        fx = ModbusFixture(client_settings(port))
        with pytest.raises(FixtureProtocolError, match="not a fixture with register map v1"):
            await fx.connect()
    finally:
        await server.shutdown()


async def test_command_counter_wraps_without_matching_an_old_echo(sim):
    # The fixture remembers echoes from long ago: CMD_SEQ 65535 accepted, 1 refused.
    sim.axes["inner"].cmd_seq_ack = 65535
    sim.axes["inner"].reject_seq, sim.axes["inner"].reject_code = 1, 1
    fx = ModbusFixture(client_settings(sim.port))
    await fx.connect()
    try:
        await fx.enable("inner")  # CMD_SEQ 1 would read as refused; 2 is used
        assert sim.axes["inner"].cmd_seq_ack == 2
        assert (await fx.status()).inner.enabled
    finally:
        await fx.close()
