"""Offline processing speed and memory (issue 2): a 17-sequence recording at 2 kHz.

Target: processing (load, validate, measure, solve, iterate) takes at most 4x a bare
`numpy.load` of the same file plus a sum over its arrays, and peak memory at most 4x the
recording's decompressed size. Both are measured in this run, best of a few repetitions.
Processing measures the sequences on all cores; its CPU time is printed too.

As a user runs it (issue 9 part 5, issue 19): `srt-station process REC.npz --json` in a
fresh process, start-up included, at most 3x a fresh `python` doing the same `numpy.load` +
sum; median of 5 runs, in turn with the baseline. The station's modules are byte-compiled
first, as an installed package's are (pip compiles them at install, Python at the first
run); with PYTHONDONTWRITEBYTECODE set, as in some shells, every fresh process would
otherwise compile them again (about 0.1 s).
"""

from __future__ import annotations

import compileall
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

import station
from station.commands.process import sequence_data
from station.recording import load_recording, save_recording
from station.sim.physics.scenario import ScenarioConfig, simulate_run
from station.srt.pipeline import process
from tests.bench.fresh import station_command, time_commands

REPEATS = 3

#: The baseline in a fresh process: what any program reading the file must pay.
_FRESH_BASELINE = """
import sys
import numpy as np
with np.load(sys.argv[1]) as z:
    total = sum(float(z[k].sum()) for k in z.files if k != "meta")
assert np.isfinite(total)
"""


def _baseline(path: Path) -> float:
    t = time.perf_counter()
    with np.load(path) as z:
        total = sum(float(z[k].sum()) for k in z.files if k != "meta")
    assert np.isfinite(total)
    return time.perf_counter() - t


def _processing(path: Path) -> tuple[float, float, int]:
    t, c = time.perf_counter(), time.process_time()
    rec = load_recording(path)
    res = process(sequence_data(rec), rec.site)
    return time.perf_counter() - t, time.process_time() - c, res.iterations


def main() -> None:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "run.npz"
        rec, _ = simulate_run(ScenarioConfig(grade="navigation", seed=1, sample_rate_hz=2000.0))
        save_recording(path, rec)
        n = sum(s.t.size for s in rec.sequences)
        raw = sum(s.t.nbytes + s.dtheta.nbytes + s.dv.nbytes for s in rec.sequences)
        del rec
        base, proc, cpu, iters = [], [], [], 0
        for _ in range(REPEATS):
            base.append(_baseline(path))
            dt, dc, iters = _processing(path)
            proc.append(dt)
            cpu.append(dc)
        tracemalloc.start()
        _processing(path)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        compileall.compile_dir(Path(station.__file__).parent, quiet=1)
        fresh = time_commands({
            "baseline": [sys.executable, "-c", _FRESH_BASELINE, str(path)],
            "process": [*station_command(), "process", str(path), "--json"],
        }, repeats=5)
    b, p = min(base), min(proc)
    print(f"recording: {n} samples, {raw / 2**20:.1f} MiB decompressed, "
          f"{path.name} on disk")
    print(f"baseline (numpy.load + sum):   {b:.3f} s")
    print(f"processing ({iters} passes):      {p:.3f} s   ratio {p / b:.2f}  (target <= 4)")
    print(f"  its CPU time (all cores):    {min(cpu):.3f} s   ratio {min(cpu) / b:.2f}")
    print(f"peak traced memory:            {peak / 2**20:.1f} MiB   ratio {peak / raw:.2f} "
          "(target <= 4)")
    fb, fp = fresh["baseline"], fresh["process"]
    print("as a user runs it, fresh processes, median of 5:")
    print(f"  baseline (python: numpy.load + sum): {fb.wall:.3f} s wall")
    print(f"  srt-station process REC --json:      {fp.wall:.3f} s wall   ratio "
          f"{fp.wall / fb.wall:.2f}  (target <= 3)")
    print(f"  its CPU time (all threads):          {fp.cpu:.3f} s        ratio "
          f"{fp.cpu / fb.cpu:.2f}")
