"""Simulated time that runs `speed` times faster than the wall clock."""

from __future__ import annotations

import asyncio
import time


class SimClock:
    """`now()` = simulated seconds since creation = wall-clock elapsed * speed.

    Reads time.monotonic() only, so it is safe to call from any task of one event loop
    (and from threads: no shared mutable state after construction).
    """

    def __init__(self, speed: float = 1.0, start: float = 0.0) -> None:
        speed = float(speed)
        if not speed > 0:
            raise ValueError(f"clock speed must be positive, got {speed!r}")
        self.speed = speed
        self.start = float(start)
        self._wall0 = time.monotonic()

    def now(self) -> float:
        """Simulated time, s."""
        return self.start + (time.monotonic() - self._wall0) * self.speed

    def wall_delay(self, sim_t: float) -> float:
        """Wall-clock seconds until simulated time sim_t (0 if already past)."""
        return max(0.0, (sim_t - self.now()) / self.speed)

    async def sleep_until(self, sim_t: float) -> None:
        """Sleep (asyncio) until simulated time sim_t."""
        delay = self.wall_delay(sim_t)
        if delay > 0:
            await asyncio.sleep(delay)
