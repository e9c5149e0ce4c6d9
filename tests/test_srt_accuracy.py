"""Recovery of known errors from simulated recordings (issue 2, "What it must reach").

The simulator (station.sim.physics) is an independent implementation of the truth:
closed-form fixture kinematics with axis tilts, angle errors and IMU mounting, earth rate,
and a sensor model applied to exact increments.
"""

from __future__ import annotations

import numpy as np
import pytest

from station.sim.physics.scenario import ScenarioConfig, simulate_run
from station.srt.params import DISPLAY_SCALE, GROUPS, INDEX, PARAM_NAMES, vector_from_dict
from station.srt.pipeline import ProcessingOptions, SequenceData, process

G = 9.80665


def _data(rec):
    return [
        SequenceData(s.key, s.spec, s.t, s.dtheta, s.dv, s.start_window_s, s.end_window_s,
                     s.rate_dps)
        for s in rec.sequences
    ]


def _errors(seed: int, size: float, bias_mps2: float) -> dict[str, float]:
    rng = np.random.default_rng(seed)
    return {n: float(rng.normal(0, bias_mps2 if n in ("lx", "ly", "lz") else size))
            for n in PARAM_NAMES}


def _run(seed: int, size: float, bias_mps2: float, iterations: int = 6, **kw):
    gyro_bias = np.deg2rad(np.array([3.0, -4.0, 5.0])) / 3600  # several deg/h, unknown
    cfg = ScenarioConfig(grade="tactical", seed=seed, noise=False,
                         errors=_errors(seed, size, bias_mps2), gyro_bias_radps=tuple(gyro_bias),
                         fixture_error_rad=1e-3, sample_rate_hz=200.0, **kw)
    rec, truth = simulate_run(cfg)
    res = process(_data(rec), rec.site, ProcessingOptions(max_iterations=iterations))
    diff = (vector_from_dict(res.errors) - vector_from_dict(truth["errors"])) / DISPLAY_SCALE
    return res, diff


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_noise_free_tactical_within_2_units(seed: int) -> None:
    res, diff = _run(seed, 1e-4, 1e-3 * G)
    assert np.max(np.abs(diff)) < 2.0, dict(zip(PARAM_NAMES, diff.round(3), strict=True))
    assert np.sqrt(np.mean(diff**2)) < 0.6
    assert res.converged and res.consistent
    # The ideal case stays where it was before issue 10 (worst 0.003-0.01) or better.
    assert np.max(np.abs(diff)) < 0.01
    assert res.warnings == ()


@pytest.mark.parametrize("seed", [4, 5])
def test_noise_free_mems_size_errors_by_iteration(seed: int) -> None:
    res, diff = _run(seed, 2e-3, 20e-3 * G)
    assert np.max(np.abs(diff)) < 3.0, dict(zip(PARAM_NAMES, diff.round(3), strict=True))
    assert np.sqrt(np.mean(diff**2)) < 1.0
    assert res.iterations >= 3  # the linear pass alone is far off at this size
    _, linear = _run(seed, 2e-3, 20e-3 * G, iterations=1)
    assert np.max(np.abs(linear)) > 10 * np.max(np.abs(diff))


def test_slow_rates_and_long_windows_still_recover() -> None:
    _, diff = _run(7, 1e-4, 1e-3 * G, rate_dps=10.0, window_s=20.0, settle_s=5.0)
    assert np.max(np.abs(diff)) < 2.0
    assert np.sqrt(np.mean(diff**2)) < 0.6


@pytest.mark.parametrize("grade", ["tactical", "mems"])
def test_reported_sigma_is_honest(grade: str) -> None:
    """Over 30 seeds, rms(error / sigma) per group lies in [0.7, 1.5].

    30 rather than 20: a group's rms over 3 correlated parameters and 20 seeds has a
    standard error of 0.1-0.15, so an honest sigma would leave [0.7, 1.5] too often."""
    ratios = []
    for seed in range(30):
        cfg = ScenarioConfig(grade=grade, seed=1000 + seed, noise=True, sample_rate_hz=100.0)
        rec, truth = simulate_run(cfg)
        res = process(_data(rec), rec.site, ProcessingOptions(max_iterations=4))
        sig = np.array([res.sigma[n] for n in PARAM_NAMES])
        ratios.append((vector_from_dict(res.errors) - vector_from_dict(truth["errors"])) / sig)
    r = np.array(ratios)
    for group in GROUPS:
        rms = float(np.sqrt(np.mean(r[:, [INDEX[n] for n in group.names]] ** 2)))
        assert 0.7 <= rms <= 1.5, f"{group.key}: rms(error/sigma) = {rms:.2f}"
