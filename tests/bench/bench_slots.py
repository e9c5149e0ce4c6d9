"""Several slots per fixture (issue 13): the readers' CPU for N IMUs, and units per hour.

The station reads each slot's IMU with its own `SerialImuReader` on one event loop. N
simulated IMUs (in their own process, so the CPU measured here, getrusage of this
process, is the readers' alone) send on N pseudo-terminals at 1 kHz, and at 10 kHz (a
1 kHz IMU simulated at speed x10). Baseline: one slot at the same rate, measured in the
same run; the figure to read is the readers' CPU per packet against it (the readers
share nothing, so N slots should cost N times one slot's share of a core). Throughput:
one fixture run of the default profile takes its planned schedule
(station/runner/schedule.py) plus homing, whatever the number of units on the fixture,
so N slots make N units per fixture run.
"""

from __future__ import annotations

import asyncio
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

from station.config import load_profile
from station.imu.reader import SerialImuReader
from station.imu.settings import ImuSettings
from station.runner.schedule import Timing, plan

SECONDS = 5.0

_SIM = """
import json, sys, time
from station.imu.settings import ImuSettings
from station.sim.imu_device import PtyLink, SimulatedImu, StationarySource
rate, seconds, n, tmp = float(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
sims = [SimulatedImu(StationarySource(rate, (1e-4, 2e-4, 3e-4), (0.1, 0.2, 9.8)),
                     PtyLink(f"{tmp}/imu{i}"), ImuSettings(port="sim", sample_rate_hz=rate))
        for i in range(n)]
print(json.dumps([s.open() for s in sims]), flush=True)
sys.stdin.readline()
for s in sims:
    s.start()
time.sleep(seconds)
for s in sims:
    s.halt(0.0)  # all stop producing at once; what is queued is not sent (not counted)
print(json.dumps([s.counts.sent for s in sims]), flush=True)
sys.stdin.readline()
for s in sims:
    s.stop()
"""


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


async def _run(n: int, rate: float, tmp: str) -> tuple[int, int, int, float, float]:
    """(sent, received, missing, CPU s, wall s) of n slots at `rate` packets/s each."""
    proc = subprocess.Popen([sys.executable, "-c", _SIM, str(rate), str(SECONDS), str(n), tmp],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert proc.stdin is not None and proc.stdout is not None
    paths = json.loads(proc.stdout.readline())
    readers = [SerialImuReader(ImuSettings(port=p, sample_rate_hz=rate)) for p in paths]
    for r in readers:
        await r.start()
    got = [0] * n

    async def consume(i: int, r: SerialImuReader) -> None:
        async with r.blocks() as blocks:
            async for b in blocks:
                got[i] += b.n

    tasks = [asyncio.create_task(consume(i, r)) for i, r in enumerate(readers)]
    while not all(r.stats.connected and not r.stats.settling for r in readers):
        await asyncio.sleep(0.01)
    cpu0, wall0 = _cpu(), time.monotonic()
    proc.stdin.write("\n")
    proc.stdin.flush()
    sent = json.loads(await asyncio.to_thread(proc.stdout.readline))
    deadline = time.monotonic() + 10
    while sum(got) < sum(sent) and time.monotonic() < deadline:
        await asyncio.sleep(0.01)
    cpu, wall = _cpu() - cpu0, time.monotonic() - wall0
    missing = sum(r.stats.missing for r in readers)
    for t in tasks:
        t.cancel()
    for r in readers:
        await r.stop()
    proc.stdin.write("\n")
    proc.stdin.flush()
    proc.wait(60)  # each simulator drains its queue for up to 2 s
    return sum(sent), sum(got), missing, cpu, wall


def main() -> None:
    results: dict[tuple[int, float], tuple[int, int, int, float, float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for rate in (1000.0, 10000.0):
            for n in (1, 4, 8):
                sub = os.path.join(tmp, f"{n}-{int(rate)}")
                os.mkdir(sub)
                results[(n, rate)] = asyncio.run(_run(n, rate, sub))
    for rate in (1000.0, 10000.0):
        what = "1 kHz" if rate == 1000.0 else "1 kHz at speed x10 (10,000 packets/s)"
        base_us = 1e6 * results[(1, rate)][3] / max(results[(1, rate)][1], 1)
        print(f"-- each slot {what}; baseline 1 slot: {base_us:.1f} us of reader CPU per "
              f"packet = {base_us * rate / 1e4:.1f} % of one core")
        for n in (1, 4, 8):
            sent, got, missing, cpu, wall = results[(n, rate)]
            us = 1e6 * cpu / max(got, 1)
            print(f"{n} slot{'s' if n > 1 else ' '}: {us:5.1f} us per packet "
                  f"({us / base_us:.2f}x the single slot) = {us * rate * n / 1e4:5.1f} % of "
                  f"one core for {n} x {rate:.0f} packets/s; packets {got} of {sent} sent, "
                  f"{sent - got} lost, {missing} missing ({cpu:.2f} s CPU in {wall:.1f} s)")
    p = load_profile()
    sched = plan(p.sequences, Timing.from_profile(p), optimise=p.optimise_schedule)
    homing_s = 30.0  # homing both axes and the first stillness wait, generously
    run_s = sched.duration_s + homing_s
    print(f"-- throughput: one fixture run of the default profile = schedule "
          f"{sched.duration_s:.0f} s + homing {homing_s:.0f} s = {run_s / 60:.1f} min of "
          "fixture time, the same for every number of units")
    for n in (1, 4, 8):
        print(f"{n} slot{'s' if n > 1 else ' '}: {n * 3600.0 / run_s:5.1f} units per hour of "
              f"fixture time ({n}x the single slot)")


if __name__ == "__main__":
    main()
