"""SimClock: simulated time runs `speed` times faster than the wall clock."""

from __future__ import annotations

import time

import pytest

from station.sim.clock import SimClock


async def test_clock_runs_at_speed_and_sleeps_until_a_simulated_time():
    clock = SimClock(speed=100.0, start=10.0)
    w0, s0 = time.monotonic(), clock.now()
    assert s0 >= 10.0
    await clock.sleep_until(s0 + 5.0)  # 5 simulated seconds = 50 ms of wall time
    wall = time.monotonic() - w0
    assert clock.now() >= s0 + 5.0
    assert 0.045 <= wall < 1.0
    assert clock.wall_delay(clock.now() - 1.0) == 0.0


@pytest.mark.parametrize("speed", [0.0, -1.0, float("nan")])
def test_clock_speed_must_be_positive(speed):
    with pytest.raises(ValueError, match="speed must be positive"):
        SimClock(speed)
