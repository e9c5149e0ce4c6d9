"""The fixture over Modbus RTU (a real serial line: two bridged pseudo-terminals), and the
simulated fixture driving the physics model that the simulated IMU reads."""

from __future__ import annotations

import asyncio
import os
import tty

import numpy as np
import pytest

from station.fixture.client import ModbusFixture
from station.fixture.settings import FixtureSettings
from station.sim.clock import SimClock
from station.sim.fixture_server import SimulatedFixture
from station.sim.physics import FixtureImperfections, FixtureTruth, ImuErrors, PhysicsModel
from station.sim.physics.axis import Axis
from station.srt.earth import Site

pytestmark = pytest.mark.timeout(60)

SPEED = 50.0
TOL = 0.01


def _raw_pty() -> tuple[int, int, str]:
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    os.set_blocking(master, False)
    return master, slave, os.ttyname(slave)


@pytest.fixture
async def serial_line():
    """Two serial device paths joined like a null-modem cable."""
    loop = asyncio.get_running_loop()
    ma, sa, path_a = _raw_pty()
    mb, sb, path_b = _raw_pty()

    def pump(src: int, dst: int) -> None:
        try:
            data = os.read(src, 4096)
        except (BlockingIOError, OSError):
            return
        os.write(dst, data)

    loop.add_reader(ma, pump, ma, mb)
    loop.add_reader(mb, pump, mb, ma)
    yield path_a, path_b
    loop.remove_reader(ma)
    loop.remove_reader(mb)
    for fd in (ma, sa, mb, sb):
        os.close(fd)


async def test_rtu_link_moves_both_axes(serial_line):
    fixture_end, station_end = serial_line
    truth = FixtureTruth(inner=Axis(5.0), outer=Axis(-5.0))
    sim = SimulatedFixture(truth, SimClock(SPEED).now, serial_port=fixture_end)
    await sim.start()
    fx = ModbusFixture(
        FixtureSettings.from_dict(
            {
                "transport": "rtu",
                "serial_port": station_end,
                "baudrate": 115200,
                "request_timeout_s": 0.5,
                "retries": 0,
                "heartbeat_period_s": 0.02,
                "heartbeat_timeout_ms": 60000,
                "poll_interval_s": 0.01,
            }
        )
    )
    try:
        await fx.connect()
        await fx.enable()
        await fx.home(timeout_s=5)
        await fx.move_absolute("inner", 180.0, 60.0, 120.0)
        await fx.move_absolute("outer", -270.0, 60.0, 120.0)
        st = await fx.wait_in_position("both", timeout_s=5)
        assert abs(st.inner.act_pos_deg - 180.0) < TOL
        assert abs(st.outer.act_pos_deg + 270.0) < TOL
        assert st.inner.homed and st.outer.homed
    finally:
        await fx.close()
        await sim.stop()


async def test_commands_move_the_physics_model_and_encoder_ignores_imperfections():
    site = Site(latitude_deg=45.0, fixture_heading_deg=30.0)
    offset = 1e-3  # rad: the outer axis's true angle is off by 1 mrad
    truth = FixtureTruth.for_site(site, FixtureImperfections(outer_angle_offset_rad=offset))
    model = PhysicsModel(site, ImuErrors.perfect(), None, truth, 100.0, seed=1)
    model.clock = SimClock(SPEED)
    async with SimulatedFixture.for_model(model) as sim:
        fx = ModbusFixture(
            FixtureSettings.from_dict(
                {"port": sim.port, "heartbeat_period_s": 0.02, "heartbeat_timeout_ms": 60000,
                 "poll_interval_s": 0.01}
            )
        )  # fmt: skip
        await fx.connect()
        try:
            await fx.enable()
            await fx.home(timeout_s=5)
            await fx.move_absolute("outer", 90.0, 30.0, 60.0)
            # The IMU simulator meanwhile generates samples from the same model.
            model.generate(50)
            st = await fx.wait_in_position("outer", timeout_s=5)
        finally:
            await fx.close()
    t = model.command_time()
    assert model.fixture.outer.state(t).pos_deg == pytest.approx(90.0, abs=1e-9)
    assert st.outer.act_pos_deg == pytest.approx(90.0, abs=1e-4)  # f32 encoder reading
    _, outer_true = truth.true_angles_rad(np.array([t]))
    assert outer_true[0] == pytest.approx(np.pi / 2 + offset, abs=1e-12)
