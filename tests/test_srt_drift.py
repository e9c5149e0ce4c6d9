"""Gyro-bias drift modelled from both windows of a sequence (issue 10 item 4;
docs/srt-math-extensions.md eqs. [18]-[20])."""

from __future__ import annotations

import numpy as np
import pytest

from station.sim.physics.imu_model import NoiseModel
from station.sim.physics.scenario import ScenarioConfig, simulate_run
from station.srt.design import TestPlan as Plan
from station.srt.design import nominal_data
from station.srt.drift import drift_intensity
from station.srt.earth import Site
from station.srt.measurements import MeasureOptions, NoiseInput, SoFar, measure
from station.srt.params import DISPLAY_SCALE, PARAM_NAMES, vector_from_dict
from station.srt.pipeline import ProcessingOptions, SequenceData, process
from station.srt.sequences import SEQUENCES

G = 9.80665
DPH = np.radians(1.0) / 3600.0


def _gm_run(seed: int):
    rng = np.random.default_rng(seed)
    errors = {n: float(rng.normal(0, 1e-3 * G if n in ("lx", "ly", "lz") else 1e-4))
              for n in PARAM_NAMES}
    cfg = ScenarioConfig(grade="tactical", seed=seed, noise=NoiseModel(0.0, 0.0, DPH, 100.0),
                         errors=errors, gyro_bias_radps=tuple(np.radians([3, -4, 5]) / 3600),
                         sample_rate_hz=100.0)
    rec, truth = simulate_run(cfg)
    data = [SequenceData(s.key, s.spec, s.t, s.dtheta, s.dv, s.start_window_s, s.end_window_s,
                         s.rate_dps) for s in rec.sequences]
    out = {}
    for mode in ("drift", "start_window"):
        res = process(data, rec.site, ProcessingOptions(MeasureOptions(gyro_bias=mode)))
        err = (vector_from_dict(res.errors) - vector_from_dict(truth["errors"])) / DISPLAY_SCALE
        sig = np.array([res.sigma[n] for n in PARAM_NAMES]) / DISPLAY_SCALE
        out[mode] = (res, err, sig)
    return out


def test_gauss_markov_gyro_drift_is_modelled_over_each_sequence() -> None:
    """Gauss-Markov gyro drift of 1 deg/h, tau 100 s, noise-free: the drift model keeps the
    worst error at most 8 ppm / urad / ug with honest sigmas; the start window's bias alone
    leaves two to five times more."""
    worst = {"drift": [], "start_window": []}
    for seed in (1, 2, 3):
        out = _gm_run(seed)
        for mode, (res, err, sig) in out.items():
            worst[mode].append(float(np.max(np.abs(err))))
            if mode == "drift":
                assert res.converged, res.stop_reason
                assert res.gyro_drift_q > 0
                assert float(np.sqrt(np.mean((err / sig) ** 2))) <= 1.6
    assert max(worst["drift"]) <= 8.0, worst
    assert sum(worst["start_window"]) >= 2.0 * sum(worst["drift"]), worst


def test_the_drift_covariance_is_what_a_random_walk_leaves() -> None:
    """Random-walk bias of a known intensity added to a nominal sequence, removed by the
    model of eq. [18] with the true change between the windows: the scatter of what is
    left in the measurements matches the model's covariance (eq. [19])."""
    seq = SEQUENCES["13"]
    plan = Plan((seq,), window_s=4.0, settle_s=1.0, sample_rate_hz=20.0)
    site = Site(45.0)
    t, dth, dv, sw, ew = nominal_data(seq, plan, site.g)
    opts = MeasureOptions(gyro_bias="drift", heading="orientation")
    known = (np.zeros(3), np.zeros(3))
    q = (0.5 * DPH) ** 2 / 10.0
    base = measure("s", seq, t, dth, dv, sw, ew, site, opts, NoiseInput(0.0, known),
                   SoFar(drift_q=q))
    rng = np.random.default_rng(7)
    dt = t[1] - t[0]
    n_s = round((sw[1] - sw[0]) / dt)
    diffs, model = [], None
    for _ in range(300):
        b = np.cumsum(rng.normal(0.0, np.sqrt(q * dt), (t.size, 3)), axis=0)
        change = b[-n_s:].mean(axis=0) - b[:n_s].mean(axis=0)
        m = measure("s", seq, t, dth + b * dt, dv, sw, ew, site, opts, NoiseInput(0.0, known),
                    SoFar(reuse=base, bias_change=change, drift_q=q))
        diffs.append(m.vector[:2] - base.vector[:2])
        model = m.drift_cov[:2, :2]
    emp = np.cov(np.array(diffs).T)
    ratio = np.diag(emp) / np.diag(model)
    assert np.all((ratio > 0.75) & (ratio < 1.33)), ratio


def test_the_drift_intensity_estimate_is_unbiased() -> None:
    rng = np.random.default_rng(3)
    q, var, span = 4e-13, np.full(3, 1e-12), np.linspace(20.0, 80.0, 17)
    est = []
    for _ in range(200):
        z = [rng.normal(0, np.sqrt(q * s + var)) for s in span]
        est.append(drift_intensity(z, [var] * span.size, span))
    assert np.mean(est) == pytest.approx(q, rel=0.1)
    assert drift_intensity([np.zeros(3)], [var], [30.0]) == 0.0  # never negative
