"""The IMU reader at 4000 packets/s through a pseudo-terminal: loss and CPU use.

The simulated IMU runs in its own process, so the CPU time measured here (getrusage of
this process) is the reader's alone. Baseline: a bare select/os.read loop draining the
same stream of bytes, measured in the same run. Target: zero loss, reader < 25 % of one
core.
"""

from __future__ import annotations

import asyncio
import json
import os
import resource
import select
import subprocess
import sys
import tempfile
import time

import numpy as np

from station.imu.reader import SerialImuReader
from station.imu.settings import ImuSettings
from station.imu.stream import ImuStats

RATE = 4000.0
SECONDS = 10.0
LOOP_LATENESS = (0.0, 0.0)  # p99, max seconds, set by _reader_run
PER_READ = (0, 0.0, 0.0, 0.0)  # reads, mean, p99 and max seconds of the reader's work per read

_SIM = """
import json, sys
from station.imu.settings import ImuSettings
from station.imu.stream import ImuStats
from station.sim.imu_device import PtyLink, SimulatedImu, StationarySource
rate, seconds, path = float(sys.argv[1]), float(sys.argv[2]), sys.argv[3]
sim = SimulatedImu(StationarySource(rate, (1e-4, 2e-4, 3e-4), (0.1, 0.2, 9.8)),
                   PtyLink(path), ImuSettings(port="sim", sample_rate_hz=rate))
print(sim.open(), flush=True)
sys.stdin.readline()
import time
sim.start(); time.sleep(seconds); sim.halt()
print(json.dumps(sim.counts.__dict__), flush=True)
sys.stdin.readline()
sim.stop()
"""


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


class _Sim:
    def __init__(self, path: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-c", _SIM, str(RATE), str(SECONDS), path],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        )
        assert self.proc.stdout is not None and self.proc.stdin is not None
        self.path = self.proc.stdout.readline().strip()

    def go(self) -> None:
        self.proc.stdin.write("\n")  # type: ignore[union-attr]
        self.proc.stdin.flush()  # type: ignore[union-attr]

    def counts(self) -> dict[str, int]:
        return json.loads(self.proc.stdout.readline())  # type: ignore[union-attr]

    def close(self) -> None:
        self.go()
        self.proc.wait(10)


async def _reader_run(path: str, sim: _Sim) -> tuple[dict[str, int], ImuStats, float, float]:
    reader = SerialImuReader(ImuSettings(port=path, sample_rate_hz=RATE))
    await reader.start()
    blocks = reader.blocks()
    samples = 0

    async def consume() -> None:
        nonlocal samples
        async for b in blocks:
            samples += b.n

    task = asyncio.create_task(consume())
    lateness: list[float] = []

    async def ticker() -> None:
        # How long the event loop is held: lateness of a 5 ms sleep, while data flow.
        while True:
            t = time.monotonic()
            await asyncio.sleep(0.005)
            lateness.append(time.monotonic() - t - 0.005)

    tick = asyncio.create_task(ticker())
    handle = reader._on_data
    durations: list[float] = []

    def timed(data: bytes) -> None:  # the reader's whole work per read, in CPU time
        # (thread CPU time: on a shared machine wall time would include preemption)
        t = time.thread_time()
        handle(data)
        durations.append(time.thread_time() - t)

    reader._on_data = timed  # type: ignore[method-assign]
    # Open and past the discard of input buffered before the open (SerialImuReader).
    while not reader.stats.connected or getattr(reader.stats, "settling", False):
        await asyncio.sleep(0.01)
    cpu0, wall0 = _cpu(), time.monotonic()
    sim.go()
    counts = await asyncio.to_thread(sim.counts)
    deadline = time.monotonic() + 5
    while reader.stats.packets < counts["sent"] and time.monotonic() < deadline:
        await asyncio.sleep(0.01)
    cpu, wall = _cpu() - cpu0, time.monotonic() - wall0
    tick.cancel()
    global LOOP_LATENESS
    LOOP_LATENESS = (float(np.percentile(lateness, 99)), max(lateness))
    global PER_READ
    PER_READ = (len(durations), float(np.mean(durations)),
                float(np.percentile(durations, 99)), max(durations))
    await reader.stop()
    await task
    assert samples == reader.stats.packets
    return counts, reader.stats, cpu, wall


def _baseline_run(sim: _Sim) -> tuple[int, float, float]:
    fd = os.open(sim.path, os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK)
    got = 0
    cpu0, wall0 = _cpu(), time.monotonic()
    sim.go()
    expected = None
    try:
        while True:
            r, _, _ = select.select([fd], [], [], 0.2)
            if r:
                got += len(os.read(fd, 65536))
            elif expected is None and sim.proc.stdout is not None:
                # The sim has halted once it prints its counts; the pipe is then readable.
                ready, _, _ = select.select([sim.proc.stdout], [], [], 0)
                if ready:
                    expected = json.loads(sim.proc.stdout.readline())["sent"] * 36
            if expected is not None and got >= expected:
                break
    finally:
        cpu, wall = _cpu() - cpu0, time.monotonic() - wall0
        os.close(fd)
    return got, cpu, wall


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        sim = _Sim(os.path.join(tmp, "imu"))
        try:
            counts, stats, cpu, wall = asyncio.run(_reader_run(sim.path, sim))
        finally:
            sim.close()
        sim = _Sim(os.path.join(tmp, "imu-baseline"))
        try:
            got, base_cpu, base_wall = _baseline_run(sim)
        finally:
            sim.close()
    s = stats
    lost = counts["sent"] - s.packets
    pct = 100.0 * cpu / wall
    base_pct = 100.0 * base_cpu / base_wall
    print(f"packets sent {counts['sent']} in {wall:.1f} s ({counts['sent'] / wall:.0f}/s)")
    print(f"reader: packets {s.packets} lost {lost} missing {s.missing} "
          f"crc_errors {s.crc_errors} resyncs {s.resyncs}")
    print(f"reader CPU {cpu:.2f} s = {pct:.1f} % of one core (target < 25 %)")
    print(f"reader CPU per read: {PER_READ[0]} reads, mean {PER_READ[1] * 1e6:.0f} us, "
          f"p99 {PER_READ[2] * 1e6:.0f} us, max {PER_READ[3] * 1e3:.2f} ms "
          "(how long the reader holds the event loop)")
    print(f"event loop lateness of a 5 ms sleep: p99 {LOOP_LATENESS[0] * 1e3:.2f} ms, "
          f"max {LOOP_LATENESS[1] * 1e3:.2f} ms")
    print(f"baseline os.read loop: {got // 36} packets, CPU {base_cpu:.2f} s = "
          f"{base_pct:.1f} % of one core")
    print(f"ratio reader/baseline CPU: {cpu / max(base_cpu, 1e-9):.1f}x")
    print("PASS" if lost == 0 and s.missing == 0 and pct < 25 else "FAIL")


if __name__ == "__main__":
    main()
