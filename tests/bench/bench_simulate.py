"""Physics simulator speed: a full 17-sequence SRT run at 2 kHz (~1.2 million samples).

Baseline, measured in the same run: drawing the same number of normal variates that the
noise model needs (9 per sample) and summing them, a bare vectorised numpy pass.
Target (physics brief): a few seconds for 1.2 million samples.
"""

from __future__ import annotations

import time

import numpy as np

from station.sim.physics import (
    GRADES,
    FixtureImperfections,
    FixtureTruth,
    PhysicsModel,
    ScenarioConfig,
    random_unit,
    simulate_run,
)
from station.srt.earth import Site


def _best(fn, repeat: int = 2) -> float:
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    cfg = ScenarioConfig(grade="tactical", seed=1, sample_rate_hz=2000.0, noise=True)
    rec, _ = simulate_run(cfg)
    n = sum(len(s.t) for s in rec.sequences)

    def baseline() -> None:
        z = np.random.default_rng(0).standard_normal((n, 9))
        z.sum(axis=0)

    def scenario() -> None:
        simulate_run(cfg)

    site = Site(45.0, 100.0, 30.0)

    def online() -> None:
        fixture = FixtureTruth.for_site(site, FixtureImperfections.random(1e-3, 1))
        model = PhysicsModel(site, random_unit("tactical", 1), GRADES["tactical"].noise,
                             fixture, 2000.0, 1)  # fmt: skip
        fixture.outer.run_at_rate(0.0, 30.0, 60.0)
        for _ in range(n // 1000):
            model.generate(1000)  # the IMU simulator's chunk size at 1 kHz

    t_base = _best(baseline)
    t_run = _best(scenario)
    t_online = _best(online)
    print(f"recorded samples          {n}")
    print(f"baseline (normals + sum)  {t_base:8.3f} s")
    print(f"simulate_run, 17 seq 2kHz {t_run:8.3f} s  ({n / t_run / 1e6:.2f} M samples/s,"
          f" includes unrecorded moves)  ratio {t_run / t_base:.1f}")
    print(f"generate() in 1000-sample chunks, {n // 1000 * 1000} samples"
          f" {t_online:8.3f} s  ratio {t_online / t_base:.1f}")
