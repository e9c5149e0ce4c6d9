"""A station on simulated hardware: the same StationService, real protocols on loopback.

One physics model (station.sim.physics) drives both simulators: the fixture is a real
Modbus TCP server on 127.0.0.1 (station.sim.fixture_server), the IMU sends real KVH
packets on a pseudo-terminal (station.sim.imu_device). With `slots` > 1 the fixture
carries that many simulated units, each with its own truth (24 errors and biases drawn
with its own seed, its own small mounting misalignment) and its own pseudo-terminal, all
turned by the same fixture axes. The station talks to them with
its production drivers (ModbusFixture, SerialImuReader), as it would to hardware.
`speed` runs simulated time faster than the wall clock; every time the runner counts is
on the IMU sample clock, so the data are those of a real-time run. The fixture and the
IMUs share one SimClock paced by the station and the machine: an IMU whose reader falls
behind, or that cannot compute its samples in time, holds it (station.sim.clock,
station.sim.imu_device), so the fixture's moves, its heartbeat watchdog and every unit's
samples wait for the slowest, and a loaded machine makes the simulation slower, not
different.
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
    """The IMU simulators' threads and the fixture simulator's commands, one at a time.

    A fixture command reads the time it takes effect and then changes the axis motion;
    if the IMU thread computed the next samples in between, those samples would miss the
    start of the motion (seen as up to a degree of turn lost inside a sequence). The
    time source therefore takes a lock that is released only when the event-loop step
    that applies the command is over, and `generate` takes the same lock.

    With several units on the fixture each has its model (sharing the fixture's axes);
    a command takes effect after the samples of every unit generated so far.
    """

    def __init__(self, models: list[PhysicsModel]) -> None:
        self.models = models
        self.lock = threading.RLock()

    def source(self, slot: int) -> _SlotSource:
        """The sample source of the unit in `slot` (from 1) for its IMU simulator."""
        return _SlotSource(self, self.models[slot - 1])

    def _time(self) -> float:
        return max(m.command_time() for m in self.models)

    def command_time(self) -> float:
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:
            return self._time()
        self.lock.acquire()
        loop.call_soon(self.lock.release)
        return self._time()


@dataclass(frozen=True)
class _SlotSource:
    serial: _Serialised
    model: PhysicsModel

    def generate(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        # Only the reservation (the times and a copy of the motion) takes the lock: the
        # computation runs outside it, so a fixture command on the event loop never
        # waits for the samples of N units being computed.
        with self.serial.lock:
            reserved = self.model.reserve(n)
        return self.model.compute(reserved)


@dataclass
class SimHandles:
    """The simulated devices behind a sim station, for fault injection and the truth."""

    model: PhysicsModel
    clock: SimClock
    fixture_server: SimulatedFixture
    imu_device: SimulatedImu
    truth: dict[str, Any]
    #: By slot (slot 1 first; the fields above are slot 1's).
    models: list[PhysicsModel] = dataclasses.field(default_factory=list)
    imu_devices: list[SimulatedImu] = dataclasses.field(default_factory=list)
    truths: list[dict[str, Any]] = dataclasses.field(default_factory=list)


async def build_sim_station(
    db: Database, profile: Profile, grade: str = "navigation", seed: int = 0,
    speed: float = 50.0, *, site: Site | None = None, sample_rate_hz: float = 1000.0,
    fixture_error_rad: float = 1e-3, noise: bool = True, station_name: str = "sim-station",
    heartbeat_timeout_ms: int | None = None, fixture_config: SimFixtureConfig | None = None,
    fixture_device: Any = None, true_site: Site | None = None, slots: int = 1,
) -> StationService:
    """A StationService on a simulated unit of `grade` drawn with `seed`; call `start()`.

    `slots`: units on the fixture; slot 1's is the unit of `seed`, slot i's is drawn
    with `slot_seed(seed, i)` and has its own mounting misalignment.

    The simulators are started here (the fixture server listens, the IMU sends); they
    are stopped by the service's `stop()`. `service.sim` holds the SimHandles.
    `fixture_config`: behaviours of the simulated fixture (ringing, idle watchdog, ...);
    `fixture_device(truth, time_source)`: another fixture device (with start(), stop()
    and port) instead of ours. `true_site`: where the simulated fixture really stands
    (default: `site`, the one the station is configured with); another latitude or
    fixture heading is a station whose configured site is wrong.
    """
    if slots < 1:
        raise ValueError(f"a fixture has at least one slot, not {slots}")
    site = site or DEFAULT_SITE
    true_site = true_site or site
    g = grade_of(grade)
    imperfections = FixtureImperfections.random(fixture_error_rad, seed)
    truth_fixture = FixtureTruth.for_site(true_site, imperfections)
    models, units, mountings = [], [], []
    for slot in range(1, slots + 1):
        s = slot_seed(seed, slot)
        # The same axes for every slot; each unit sits in its socket a little differently.
        mounted = imperfections if slot == 1 else dataclasses.replace(
            imperfections,
            mounting_rad=FixtureImperfections.random(fixture_error_rad, s).mounting_rad)
        fixture_of_slot = truth_fixture if slot == 1 else FixtureTruth(
            mounted, truth_fixture.heading_deg, truth_fixture.inner, truth_fixture.outer)
        unit = random_unit(grade, s)
        models.append(PhysicsModel(true_site, unit, g.noise if noise else None,
                                   fixture_of_slot, sample_rate_hz, s))
        units.append(unit)
        mountings.append(mounted)
    # Started once the models are built (the noise streams' imports take a while).
    clock = SimClock(speed)
    for m in models:
        m.clock = clock
    model = models[0]
    # The watchdog counts fixture (simulated) time: give it about one wall second. (A
    # stalled event loop stalls the readers too, whose IMUs then hold the clock: the
    # watchdog stands still with it, for up to the IMUs' max_stale_s.)
    hb_timeout_ms = heartbeat_timeout_ms or int(min(65535, max(1000, math.ceil(speed * 1000.0))))
    serial = _Serialised(models)
    cfg = dataclasses.replace(fixture_config or SimFixtureConfig(),
                              heartbeat_timeout_ms=hb_timeout_ms)
    server = (fixture_device or (lambda f, now: SimulatedFixture(f, now, cfg)))(
        truth_fixture, serial.command_time)
    await server.start()
    device = ImuSettings(port="sim", sample_rate_hz=sample_rate_hz)
    # Several units: samples computed every 20 ms of wall time, not every 2 ms tick.
    batch_s = 0.02 if slots > 1 else 0.0
    imu_devs = [SimulatedImu(serial.source(slot), PtyLink(), device, clock=clock,
                             seed=slot_seed(seed, slot), produce_every_s=batch_s)
                for slot in range(1, slots + 1)]
    readers = [SerialImuReader(ImuSettings(port=d.start(), sample_rate_hz=sample_rate_hz))
               for d in imu_devs]
    fixture = ModbusFixture(FixtureSettings(
        host="127.0.0.1", port=server.port, heartbeat_period_s=0.1,
        # Status polling every 10 ms: at speed 50 the default 20 ms is a second of
        # simulated station time lost at every wait.
        poll_interval_s=0.01,
        heartbeat_timeout_ms=hb_timeout_ms,
    ))
    truths: list[dict[str, Any]] = [{
        **unit.as_dict(), "grade": grade, "seed": int(seed), "slot": slot,
        "unit_seed": slot_seed(seed, slot), "slots": slots,
        "fixture_imperfections": mounted.as_dict(), "noise": bool(noise),
        "speed": float(speed), "sample_rate_hz": float(sample_rate_hz),
    } for slot, (unit, mounted) in enumerate(zip(units, mountings, strict=True), start=1)]

    async def stop_sims() -> None:
        for d in imu_devs:
            d.stop()
        await server.stop()

    service = StationService(db, fixture, readers if slots > 1 else readers[0],
                             station_name=station_name, site=site, profile=profile,
                             sim_truth=truths if slots > 1 else truths[0],
                             model=f"simulated {grade}", on_stop=stop_sims)
    service.sim = SimHandles(model, clock, server, imu_devs[0], truths[0], models, imu_devs,
                             truths)
    return service


def slot_seed(seed: int, slot: int) -> int:
    """The seed of the simulated unit in `slot` (from 1) of a fixture run drawn with
    `seed`: slot 1's unit is that of a one-slot run with the same seed."""
    return int(seed) + 7919 * (slot - 1)
