"""ImuStream subscriptions, on the real reader over a real pty."""

from __future__ import annotations

import asyncio
import time

import numpy as np

from station.imu.reader import SerialImuReader
from station.imu.settings import ImuSettings
from station.sim.imu_device import PtyLink, SimulatedImu, StationarySource


async def test_subscribers_get_the_same_blocks_and_stop_ends_them() -> None:
    sim = SimulatedImu(StationarySource(1000.0), PtyLink(), speed=2.0)
    reader = SerialImuReader(ImuSettings(port=sim.open()))
    await reader.start()
    a, b = reader.blocks(), reader.blocks()
    late = None
    try:
        deadline = time.monotonic() + 5
        while not reader.stats.connected and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        sim.start()
        first = await a.get(timeout=5.0)
        assert first is not None and first.first_index == 0
        late = reader.blocks()  # sees only what is published after it subscribed
        await asyncio.sleep(0.5)
        b.close()
        await asyncio.sleep(0.2)
    finally:
        sim.stop()
        await reader.stop()
    got_a = [first] + [blk async for blk in a]
    got_b = [blk async for blk in b]
    got_late = [blk async for blk in late]
    assert sum(x.n for x in got_a) == reader.stats.packets
    assert got_b and got_b[0] is first and len(got_b) < len(got_a)
    assert got_late and got_late[0].first_index > 0
    assert got_late[-1] is got_a[-1]
    index = np.concatenate([x.first_index + np.arange(x.n) for x in got_a])
    np.testing.assert_array_equal(index, np.arange(len(index)))
    assert await a.get(timeout=0.1) is None  # ended
