"""Simulated time paced by its consumers: a reader that falls behind holds the clock.

The simulated world (fixture, watchdog, every IMU) reads one SimClock; a simulated IMU
whose link will not take its backlog holds it, so a station that falls behind makes the
simulation slower, never different (station/sim/clock.py, station/sim/imu_device.py).
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable

import pytest

from station.imu.settings import ImuSettings
from station.sim.clock import SimClock
from station.sim.imu_device import PtyLink, SimulatedImu, StationarySource

PACKET = 36  # KVH packet, bytes


class Trace:
    """(wall before, simulated, wall after) readings of a clock: between two readings the
    clock may advance by at most speed * the wall time between them (no jump)."""

    def __init__(self, clock: SimClock) -> None:
        self.clock = clock
        self.points: list[tuple[float, float, float]] = []

    def read(self) -> float:
        w0 = time.monotonic()
        t = self.clock.now()
        self.points.append((w0, t, time.monotonic()))
        return t

    def check_continuous(self) -> None:
        for (a0, ta, _), (_, tb, b1) in zip(self.points, self.points[1:], strict=False):
            assert ta <= tb <= ta + self.clock.speed * (b1 - a0) + 1e-9


def test_a_held_clock_stands_still_and_continues_from_there() -> None:
    clock = SimClock(speed=100.0)
    trace = Trace(clock)
    trace.read()
    time.sleep(0.02)
    a, b = object(), object()
    clock.hold(a)
    held_at = trace.read()
    time.sleep(0.05)
    clock.hold(b)
    clock.hold(a, False)  # b still holds
    time.sleep(0.05)
    assert trace.read() == held_at and clock.held
    clock.hold(a, False)  # a second release of a is nothing
    clock.hold(b, False)
    assert not clock.held
    time.sleep(0.05)
    after = trace.read()
    trace.check_continuous()  # no jump over the 0.1 s held
    assert after >= held_at + 100.0 * 0.05 * 0.9
    assert clock.held_wall_s >= 0.1
    held_total = clock.held_wall_s
    time.sleep(0.01)
    assert clock.held_wall_s == held_total


class PtyReader:
    """Reads the pty's slave in a thread, as fast as it can, unless `stalled`."""

    def __init__(self, path: str) -> None:
        self.fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY)
        self.bytes = 0
        self.stalled = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            if not self.stalled.is_set():
                try:
                    self.bytes += len(os.read(self.fd, 1 << 16))
                    continue
                except BlockingIOError:
                    pass
                except OSError:  # the device closed the pty
                    return
            time.sleep(0.002)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        os.close(self.fd)


def _watch(trace: Trace, seconds: float) -> float:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        trace.read()
        time.sleep(0.005)
    return trace.read()


@pytest.mark.parametrize("produce_every_s", [0.0, 0.02])
def test_a_stalled_reader_holds_the_clock_until_it_catches_up(produce_every_s: float) -> None:
    rate, speed, stall_s = 1000.0, 50.0, 0.8
    clock = SimClock(speed)
    trace = Trace(clock)
    sim = SimulatedImu(StationarySource(rate), PtyLink(),
                       ImuSettings(port="sim", sample_rate_hz=rate), clock=clock,
                       produce_every_s=produce_every_s)
    assert stall_s < sim.stale_s
    reader = PtyReader(sim.start())
    try:
        _watch(trace, 0.3)
        # The reader stalls: the clock runs only until the link's buffer and the lead are
        # full, not the 40 s of samples a wall-clock simulation would make meanwhile.
        reader.stalled.set()
        stalled_at = trace.read()
        time.sleep(stall_s)
        ahead = trace.read() - stalled_at
        assert clock.held
        assert ahead < 0.25 * speed * stall_s, f"the clock ran {ahead:.1f} s on"
        # The reader takes the backlog and more: the clock continues from where it stood.
        reader.stalled.clear()
        assert _watch(trace, 0.5) > stalled_at + ahead + 0.5
        trace.check_continuous()
        sim.halt()
        c = sim.counts
        deadline = time.monotonic() + 5.0
        while reader.bytes < c.produced * PACKET and time.monotonic() < deadline:
            time.sleep(0.01)
        # Nothing was lost: every sample produced reached the reader, in full.
        assert c.unsent == 0 and c.sent == c.produced and reader.bytes == c.produced * PACKET
    finally:
        sim.stop()
        reader.close()
    assert not clock.held  # a stopped device holds nothing


def _two_devices(speed: float) -> tuple[SimClock, list[SimulatedImu], list[PtyReader]]:
    clock = SimClock(speed)
    sims = [SimulatedImu(StationarySource(1000.0), PtyLink(),
                         ImuSettings(port="sim", sample_rate_hz=1000.0), clock=clock)
            for _ in range(2)]
    return clock, sims, [PtyReader(s.start()) for s in sims]


def _until(cond: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, what
        time.sleep(0.01)


def test_a_reader_gone_lets_the_other_devices_go_on() -> None:
    # Slot 1's reader stops reading (a closed port, a lost IMU) while slot 2's reads on:
    # after stale_s the device stops holding the clock, so slot 2 keeps getting data
    # (the runner gives up on an IMU silent for 3 s).
    speed = 50.0
    clock, sims, readers = _two_devices(speed)
    try:
        time.sleep(0.2)
        readers[0].stalled.set()
        _until(lambda: clock.held, 3.0, "the device never held the clock")
        w0 = time.monotonic()
        _until(lambda: not clock.held, sims[0].stale_s + 2.0,
               "a link nobody reads holds the clock")
        assert time.monotonic() - w0 < sims[0].stale_s + 1.0
        got, t = readers[1].bytes, clock.now()
        time.sleep(0.3)
        assert clock.now() >= t + speed * 0.3 * 0.2
        assert readers[1].bytes > got + 0.3 * speed * 1000.0 * 0.1 * PACKET
    finally:
        for r in readers:
            r.stalled.clear()
        for s in sims:
            s.stop()
        for r in readers:
            r.close()


def test_a_station_stalled_as_a_whole_is_waited_for() -> None:
    # Every reader stops for longer than stale_s (the station's event loop stalled): the
    # clock stays where it stood, and goes on once they read again.
    clock, sims, readers = _two_devices(50.0)
    try:
        time.sleep(0.2)
        for r in readers:
            r.stalled.set()
        _until(lambda: clock.held, 3.0, "the devices never held the clock")
        t, stall_s = clock.now(), sims[0].stale_s + 1.0
        time.sleep(stall_s)
        # (A device whose reader had just caught up when the stall began looks like
        # evidence of a running station for a moment: the clock may creep, not run.)
        assert clock.held and clock.now() - t < 0.1 * clock.speed * stall_s
        for r in readers:
            r.stalled.clear()
        _until(lambda: clock.now() > t + 5.0, 3.0, "the clock to go on")
    finally:
        for r in readers:
            r.stalled.clear()
        for s in sims:
            s.stop()
        for r in readers:
            r.close()
