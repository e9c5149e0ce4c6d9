"""Schedule: planned station time of the default profile, optimised against naive.

Prints both durations and their ratio for the default profile (10 s windows) and for
shorter and longer windows, where sharing a window saves less or more; and the time the
planner itself takes (a baseline: planning without optimisation, same run).
"""

from __future__ import annotations

import time

from station.config import load_profile, profile_with
from station.runner.schedule import Timing, plan


def main() -> None:
    base = load_profile()
    for window in (2.0, 10.0, 30.0):
        p = profile_with(base, **{"windows.length_s": window})
        t = Timing.from_profile(p)
        t0 = time.perf_counter()
        naive = plan(p.sequences, t, optimise=False)
        t1 = time.perf_counter()
        s = plan(p.sequences, t)
        t2 = time.perf_counter()
        print(f"windows {window:4.0f} s: optimised {s.duration_s:6.0f} s, naive "
              f"{naive.duration_s:6.0f} s, ratio {s.duration_s / naive.duration_s:.3f} "
              f"({s.shared_windows} shared windows); planning {1e3 * (t2 - t1):.0f} ms vs "
              f"{1e3 * (t1 - t0):.1f} ms unoptimised")


if __name__ == "__main__":
    main()
