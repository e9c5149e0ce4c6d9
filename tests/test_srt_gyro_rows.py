"""The gyro rows of a sequence and their joint block with its measurements
(docs/srt-math-extensions.md eq. [23]): sensitivities checked by finite differences on a
simulated sequence, the shared noise by Monte Carlo."""

from __future__ import annotations

import numpy as np
import pytest

from station.sim.physics.scenario import ScenarioConfig, simulate_run
from station.srt.compensation import CoefficientSet
from station.srt.design import TestPlan as Plan
from station.srt.design import nominal_data
from station.srt.earth import Site
from station.srt.measurements import MeasureOptions, NoiseInput, SoFar, measure
from station.srt.params import ALL_NAMES, N_PARAMS
from station.srt.pipeline import ProcessingOptions, SequenceData, measure_sequence
from station.srt.sequences import SEQUENCES


@pytest.fixture(scope="module")
def sequences():
    cfg = ScenarioConfig(grade="tactical", seed=1, noise=False, sample_rate_hz=100.0,
                         sequences=("4", "7", "9", "13"))
    rec, _ = simulate_run(cfg)
    return rec.site, [SequenceData(s.key, s.spec, s.t, s.dtheta, s.dv, s.start_window_s,
                                   s.end_window_s, s.rate_dps) for s in rec.sequences]


def test_sensitivities_match_finite_differences(sequences) -> None:
    """Applying a correction (coefficients, azimuth, bias change) changes the measurement
    vector and the gyro rows by minus their modelled sensitivity times it."""
    site, data = sequences
    opts = ProcessingOptions(g_sensitivity=True)
    rng = np.random.default_rng(4)
    x = np.zeros(len(ALL_NAMES))
    x[:N_PARAMS] = rng.normal(0, 2e-6, N_PARAMS)
    x[N_PARAMS:] = rng.normal(0, 1e-8, 9)
    coef = CoefficientSet.nominal().updated(x, np.zeros(3))
    db = np.array([1e-8, -2e-8, 1.5e-8])
    for d in data:
        m0 = measure_sequence(d, site, opts)
        cases = [
            (measure_sequence(d, site, opts, coef, m0), m0.h @ x, m0.noise.a_z @ x),
            (measure_sequence(d, site, opts, None, m0, azimuth_rad=1e-5),
             m0.noise.j_psi * 1e-5, m0.noise.j_z * 1e-5),
            (measure_sequence(d, site, opts, None, m0, bias_change=db), m0.j_db @ db,
             m0.z_db @ db),
        ]
        for m1, dvec, dz in cases:
            np.testing.assert_allclose(m1.vector - m0.vector, -dvec, rtol=0.02,
                                       atol=1e-3 * np.abs(dvec).max() + 1e-12)
            # (the gyro rows' earth-rate-level terms are modelled to a few per cent of
            # their largest component: the attitude error at the end window is taken as
            # the end-minus-start average)
            np.testing.assert_allclose(m1.heading_z - m0.heading_z, -dz, rtol=0.02,
                                       atol=0.02 * np.abs(dz).max() + 1e-16)


def test_the_joint_noise_of_measurements_and_gyro_rows() -> None:
    """White gyro and accelerometer noise on a nominal sequence: the sample covariance of
    (measurement vector, gyro rows) matches the modelled block, cross terms included."""
    seq = SEQUENCES["9"]
    plan = Plan((seq,), window_s=4.0, settle_s=1.0, sample_rate_hz=50.0)
    site = Site(45.0)
    t, dth, dv, sw, ew = nominal_data(seq, plan, site.g)
    sg, sa = np.full(3, 3e-6), np.full(3, 3e-5)
    opts = MeasureOptions(gyro_bias="start_window", heading="orientation")
    base = measure("s", seq, t, dth, dv, sw, ew, site, opts, NoiseInput(0.0, (sg, sa)))
    rng = np.random.default_rng(9)
    draws = []
    for _ in range(400):
        m = measure("s", seq, t, dth + rng.normal(0, 3e-6, dth.shape),
                    dv + rng.normal(0, 3e-5, dv.shape), sw, ew, site, opts,
                    NoiseInput(0.0, (sg, sa)), SoFar(reuse=base))
        draws.append(np.concatenate([m.vector, m.heading_z]))
    emp = np.cov(np.array(draws).T)
    nm = base.noise
    model_cross = nm.cross
    scale = np.sqrt(np.outer(np.diag(nm.cov), nm.var_z))
    np.testing.assert_allclose(emp[:4, 4:] / scale, model_cross / scale, atol=0.16)
    np.testing.assert_allclose(np.diag(emp)[4:] / nm.var_z, 1.0, atol=0.2)
    np.testing.assert_allclose(np.diag(emp)[:2] / np.diag(nm.cov)[:2], 1.0, atol=0.2)
