"""Simulated time that runs `speed` times faster than the wall clock, paced by its consumers.

The simulated world (fixture physics, its heartbeat watchdog, every simulated IMU) reads
one `SimClock`. A simulated device whose consumer falls behind (the station's reader
does not take the samples as fast as they are made) holds the clock: `now()` stops where
it is and, once the last holder lets go, continues from that value at `speed` (monotonic
and continuous, no jump). Falling behind therefore makes a simulation slower, never
different: what the station measures does not depend on the machine's load. The devices
also say here whether their readers have caught up (`caught_up`), so that one whose
reader has gone quiet can tell a lost reader from a station stalled as a whole
(station.sim.imu_device).
"""

from __future__ import annotations

import asyncio
import threading
import time


class SimClock:
    """`now()` = simulated seconds since creation = wall-clock time elapsed while nobody
    held the clock, * speed.

    Reads time.monotonic(); safe to call from any task and any thread (a lock guards the
    holders and the running start point).
    """

    def __init__(self, speed: float = 1.0, start: float = 0.0) -> None:
        speed = float(speed)
        if not speed > 0:
            raise ValueError(f"clock speed must be positive, got {speed!r}")
        self.speed = speed
        self._lock = threading.Lock()
        # Running: now = _start + (monotonic - _wall0) * speed. Held: now = _start.
        self._start = float(start)
        self._wall0 = time.monotonic()
        self._holders: set[object] = set()
        self._caught_up: set[object] = set()  # devices whose readers have taken everything
        self._held_wall = 0.0  # wall seconds held so far, finished holds only
        self._held_since: float | None = None

    def now(self) -> float:
        """Simulated time, s."""
        with self._lock:
            if self._holders:
                return self._start
            return self._start + (time.monotonic() - self._wall0) * self.speed

    def hold(self, holder: object, held: bool = True) -> None:
        """`holder` holds the clock (held=True) or lets it go; the clock stands still while
        anyone holds it and then continues from where it stopped. Idempotent per holder."""
        with self._lock:
            wall = time.monotonic()
            if held and holder not in self._holders:
                if not self._holders:
                    self._start += (wall - self._wall0) * self.speed
                    self._held_since = wall
                self._holders.add(holder)
            elif not held and holder in self._holders:
                self._holders.discard(holder)
                if not self._holders:
                    self._wall0 = wall
                    assert self._held_since is not None
                    self._held_wall += wall - self._held_since
                    self._held_since = None

    def caught_up(self, device: object, caught_up: bool) -> None:
        """`device`'s reader has taken everything sent (True) or not: with a device whose
        reader nobody has seen read for a while, another device caught up tells a reader
        gone (the station reads the others) from a station stalled as a whole."""
        with self._lock:
            if caught_up:
                self._caught_up.add(device)
            else:
                self._caught_up.discard(device)

    def others_caught_up(self, device: object) -> bool:
        """Whether some device other than `device` has its reader caught up."""
        with self._lock:
            return bool(self._caught_up - {device})

    @property
    def held(self) -> bool:
        with self._lock:
            return bool(self._holders)

    @property
    def held_wall_s(self) -> float:
        """Wall seconds the clock has stood still so far (how much the consumers slowed
        the simulation)."""
        with self._lock:
            ongoing = 0.0 if self._held_since is None else time.monotonic() - self._held_since
            return self._held_wall + ongoing

    def wall_delay(self, sim_t: float) -> float:
        """Wall-clock seconds until simulated time sim_t if nobody holds the clock
        (0 if already past)."""
        return max(0.0, (sim_t - self.now()) / self.speed)

    async def sleep_until(self, sim_t: float) -> None:
        """Sleep (asyncio) until simulated time sim_t (longer while the clock is held)."""
        while (delay := self.wall_delay(sim_t)) > 0:
            await asyncio.sleep(delay)
