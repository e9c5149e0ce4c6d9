"""The simulated fixture served from a thread with its own event loop, for tests that
drive it from synchronous code (the `srt-station fixture` commands, `fixture check`)."""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import Iterator

from station.sim.clock import SimClock
from station.sim.fixture_server import SimFixtureConfig, SimulatedFixture
from station.sim.physics.axis import Axis
from station.sim.physics.fixture_model import FixtureTruth


@contextlib.contextmanager
def threaded_fixture(cfg: SimFixtureConfig | None = None, speed: float = 50.0,
                     inner_deg: float = 0.0, outer_deg: float = 0.0) -> Iterator[int]:
    """Serve on an ephemeral loopback port (yielded) until the block ends."""
    ready = threading.Event()
    box: dict = {}

    async def serve() -> None:
        truth = FixtureTruth(inner=Axis(inner_deg), outer=Axis(outer_deg))
        async with SimulatedFixture(truth, SimClock(speed).now, cfg) as sim:
            box["port"], box["stop"] = sim.port, asyncio.Event()
            box["loop"] = asyncio.get_running_loop()
            ready.set()
            await box["stop"].wait()

    thread = threading.Thread(target=asyncio.run, args=(serve(),), daemon=True)
    thread.start()
    assert ready.wait(10), "the simulated fixture did not start"
    try:
        yield box["port"]
    finally:
        box["loop"].call_soon_threadsafe(box["stop"].set)
        thread.join(10)
