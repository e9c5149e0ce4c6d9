"""Start-up cost of the CLI: `srt-station --help` and every subcommand's `--help`.

Baseline, measured in the same run: a fresh `python -c "import numpy"`, the floor of any
command that computes. Target (issue 9 part 5): every `--help` at most 2.5x the baseline.
Each figure is the median wall time of 5 fresh processes, run in turn with the baseline.
"""

from __future__ import annotations

import sys

from tests.bench.fresh import station_command, time_commands

#: Every subcommand of `srt-station`, in the order of its --help.
SUBCOMMANDS = ("simulate", "process", "design", "imu", "fixture", "sim", "calibrate", "db",
               "serve", "user", "token")
TARGET = 2.5


def main() -> None:
    cmd = station_command()
    commands = {"baseline": [sys.executable, "-c", "import numpy"],
                "srt-station --help": [*cmd, "--help"]}
    for name in SUBCOMMANDS:
        commands[f"srt-station {name} --help"] = [*cmd, name, "--help"]
    timings = time_commands(commands, repeats=5)
    base = timings.pop("baseline").wall
    print(f"baseline (python -c 'import numpy'):  {base * 1e3:6.0f} ms wall, median of 5")
    worst = 0.0
    for name, t in timings.items():
        ratio = t.wall / base
        worst = max(worst, ratio)
        print(f"{name:<30} {t.wall * 1e3:6.0f} ms   ratio {ratio:5.2f}")
    print(f"slowest --help: ratio {worst:.2f}  (target <= {TARGET})")
