"""Timing whole commands as a user runs them: each in a fresh process, from outside.

Commands of one comparison run in turn (A B A B ...), so that a machine whose speed drifts
during the run slows all of them alike; the figure quoted is the median of the runs.
"""

from __future__ import annotations

import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Timing:
    """Wall and CPU (user + system, all threads) seconds of each run of one command."""

    wall_s: tuple[float, ...]
    cpu_s: tuple[float, ...]

    @property
    def wall(self) -> float:
        return statistics.median(self.wall_s)

    @property
    def cpu(self) -> float:
        return statistics.median(self.cpu_s)


def station_command() -> list[str]:
    """`srt-station` as installed beside this interpreter (what a user types), else the module."""
    script = Path(sys.executable).parent / "srt-station"
    if script.exists():
        return [str(script)]
    found = shutil.which("srt-station")
    return [found] if found else [sys.executable, "-m", "station.cli"]


def _once(argv: list[str]) -> tuple[float, float]:
    with tempfile.TemporaryFile() as err:  # a file, not a pipe: a chatty command cannot block
        t0 = time.perf_counter()
        proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=err)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
        proc.returncode = code = os.waitstatus_to_exitcode(status)
        if code != 0:
            err.seek(0)
            text = err.read().decode(errors="replace").strip()[-400:]
            raise RuntimeError(f"{' '.join(argv)} exited {code}: {text}")
    return wall, usage.ru_utime + usage.ru_stime


def time_commands(commands: dict[str, list[str]], repeats: int = 5, warmup: int = 1
                  ) -> dict[str, Timing]:
    """Run every command `warmup` times uncounted, then `repeats` rounds of all in turn."""
    for _ in range(warmup):
        for argv in commands.values():
            _once(argv)
    wall: dict[str, list[float]] = {k: [] for k in commands}
    cpu: dict[str, list[float]] = {k: [] for k in commands}
    for _ in range(repeats):
        for name, argv in commands.items():
            w, c = _once(argv)
            wall[name].append(w)
            cpu[name].append(c)
    return {k: Timing(tuple(wall[k]), tuple(cpu[k])) for k in commands}
