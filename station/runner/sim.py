"""A station on simulated hardware: the same StationService, real protocols on loopback.

One physics model (station.sim.physics) drives both simulators: the fixture is a real
Modbus TCP server on 127.0.0.1 (station.sim.fixture_server), the IMU sends real KVH
packets on a pseudo-terminal (station.sim.imu_device). The station talks to them with
its production drivers (ModbusFixture, SerialImuReader), as it would to hardware.
`speed` runs simulated time faster than the wall clock; every time the runner counts is
on the IMU sample clock, so the data are those of a real-time run.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

from station.config import Profile
from station.fixture.client import ModbusFixture
from station.fixture.settings import FixtureSettings
from station.imu.reader import SerialImuReader
from station.imu.settings import ImuSettings
from station.runner.service import StationService
from station.sim.clock import SimClock
from station.sim.fixture_server import SimFixtureConfig, SimulatedFixture
from station.sim.imu_device import PtyLink, SimulatedImu
from station.sim.physics import (
    FixtureImperfections,
    FixtureTruth,
    PhysicsModel,
    random_unit,
)
from station.sim.physics import grade as grade_of
from station.srt.earth import Site
from station.store.db import Database

DEFAULT_SITE = Site(latitude_deg=45.0, height_m=100.0, fixture_heading_deg=30.0)


class _Serialised:
    """The IMU simulator's thread and the fixture simulator's commands, one at a time.

    A fixture command reads the time it takes effect and then changes the axis motion;
    if the IMU thread computed the next samples in between, those samples would miss the
    start of the motion (seen as up to a degree of turn lost inside a sequence). The
    time source therefore takes a lock that is released only when the event-loop step
    that applies the command is over, and `generate` takes the same lock.
    """

    def __init__(self, model: PhysicsModel) -> None:
        self.model = model
        self.lock = threading.RLock()

    def generate(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        with self.lock:
            return self.model.generate(n)

    def command_time(self) -> float:
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:
            return self.model.command_time()
        self.lock.acquire()
        loop.call_soon(self.lock.release)
        return self.model.command_time()


@dataclass
class SimHandles:
    """The simulated devices behind a sim station, for fault injection and the truth."""

    model: PhysicsModel
    clock: SimClock
    fixture_server: SimulatedFixture
    imu_device: SimulatedImu
    truth: dict[str, Any]


async def build_sim_station(
    db: Database, profile: Profile, grade: str = "navigation", seed: int = 0,
    speed: float = 50.0, *, site: Site | None = None, sample_rate_hz: float = 1000.0,
    fixture_error_rad: float = 1e-3, noise: bool = True, station_name: str = "sim-station",
    heartbeat_timeout_ms: int | None = None, fixture_config: SimFixtureConfig | None = None,
    fixture_device: Any = None, true_site: Site | None = None,
) -> StationService:
    """A StationService on a simulated unit of `grade` drawn with `seed`; call `start()`.

    The simulators are started here (the fixture server listens, the IMU sends); they
    are stopped by the service's `stop()`. `service.sim` holds the SimHandles.
    `fixture_config`: behaviours of the simulated fixture (ringing, idle watchdog, ...);
    `fixture_device(truth, time_source)`: another fixture device (with start(), stop()
    and port) instead of ours. `true_site`: where the simulated fixture really stands
    (default: `site`, the one the station is configured with); another latitude or
    fixture heading is a station whose configured site is wrong.
    """
    site = site or DEFAULT_SITE
    true_site = true_site or site
    g = grade_of(grade)
    unit = random_unit(grade, seed)
    imperfections = FixtureImperfections.random(fixture_error_rad, seed)
    truth_fixture = FixtureTruth.for_site(true_site, imperfections)
    model = PhysicsModel(true_site, unit, g.noise if noise else None, truth_fixture,
                         sample_rate_hz, seed)
    clock = SimClock(speed)
    model.clock = clock
    # The watchdog counts fixture (simulated) time: give it about one wall second.
    hb_timeout_ms = heartbeat_timeout_ms or int(min(65535, max(1000, math.ceil(speed * 1000.0))))
    serial = _Serialised(model)
    cfg = dataclasses.replace(fixture_config or SimFixtureConfig(),
                              heartbeat_timeout_ms=hb_timeout_ms)
    server = (fixture_device or (lambda f, now: SimulatedFixture(f, now, cfg)))(
        truth_fixture, serial.command_time)
    await server.start()
    device = ImuSettings(port="sim", sample_rate_hz=sample_rate_hz)
    imu_dev = SimulatedImu(serial, PtyLink(), device, clock=clock, seed=seed)
    path = imu_dev.start()
    reader = SerialImuReader(ImuSettings(port=path, sample_rate_hz=sample_rate_hz))
    fixture = ModbusFixture(FixtureSettings(
        host="127.0.0.1", port=server.port, heartbeat_period_s=0.1,
        # Status polling every 10 ms: at speed 50 the default 20 ms is a second of
        # simulated station time lost at every wait.
        poll_interval_s=0.01,
        heartbeat_timeout_ms=hb_timeout_ms,
    ))
    truth: dict[str, Any] = {
        **unit.as_dict(), "grade": grade, "seed": int(seed),
        "fixture_imperfections": imperfections.as_dict(), "noise": bool(noise),
        "speed": float(speed), "sample_rate_hz": float(sample_rate_hz),
    }

    async def stop_sims() -> None:
        imu_dev.stop()
        await server.stop()

    service = StationService(db, fixture, reader, station_name=station_name, site=site,
                             profile=profile, sim_truth=truth, model=f"simulated {grade}",
                             on_stop=stop_sims)
    service.sim = SimHandles(model, clock, server, imu_dev, truth)
    return service
