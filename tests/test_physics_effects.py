"""The simulator's sensor effects beyond the 24 SRT parameters (issue 10 item 7):
g-sensitivity, Gauss-Markov drift of both triads, quantisation with the residual carried,
a bias ramp with temperature, grade presets, and the truth that records them."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from station.sim.physics import (
    GRADES,
    FixtureTruth,
    ImuErrors,
    NoiseModel,
    PhysicsModel,
    ScenarioConfig,
    simulate_run,
)
from station.sim.physics.imu_model import Quantization, ThermalModel
from station.srt.earth import Site
from station.srt.params import DEG_H_G, G_NAMES

SITE = Site(45.0, 100.0, 30.0)


def _model(unit=None, noise=None, quantization=None, rate=100.0, seed=1) -> PhysicsModel:
    return PhysicsModel(SITE, unit or ImuErrors(), noise, FixtureTruth.for_site(SITE), rate,
                        seed, quantization=quantization)


def test_g_sensitivity_adds_g_times_the_velocity_increment() -> None:
    """Two stationary orientations, z down and z up: the gyro outputs differ from a perfect
    unit's by G f, f = -g C^T down, i.e. by -2 g G e_z between them (eq. [15])."""
    g_mat = np.arange(9.0).reshape(3, 3) * DEG_H_G
    out = {}
    for label, unit in (("g", ImuErrors(g_sensitivity=g_mat)), ("perfect", ImuErrors())):
        rates = []
        for outer in (0.0, 180.0):
            m = _model(unit)
            m.fixture.outer.move_absolute(0.0, outer, 1e6, 1e9)
            m.generate(100)  # arrive
            _, dth, dv = m.generate(500)
            rates.append((dth.sum(0) / 5.0, dv.sum(0) / 5.0))
        out[label] = rates
    for k in range(2):
        expected = g_mat @ out["perfect"][k][1]
        np.testing.assert_allclose(out["g"][k][0] - out["perfect"][k][0], expected, atol=1e-15)
    diff = (out["g"][0][0] - out["perfect"][0][0]) - (out["g"][1][0] - out["perfect"][1][0])
    np.testing.assert_allclose(diff, -2 * SITE.g * g_mat[:, 2], rtol=1e-3)


def test_quantisation_carries_the_residual() -> None:
    """Outputs are whole bits, and their running sum (over chunks of any size) never
    departs from the exact running sum by more than half a bit: nothing is lost."""
    q = Quantization(1e-6, 1e-5)
    exact, quant = _model(), _model(quantization=q)
    e_th, e_dv, q_th, q_dv = [], [], [], []
    for n in (777, 1, 3000, 222):
        _, a, b = exact.generate(n)
        _, c, d = quant.generate(n)
        e_th.append(a), e_dv.append(b), q_th.append(c), q_dv.append(d)
    for exact_out, quant_out, lsb in ((e_th, q_th, q.gyro_rad), (e_dv, q_dv, q.accel_mps)):
        x, y = np.concatenate(exact_out), np.concatenate(quant_out)
        assert np.allclose(y / lsb, np.round(y / lsb), atol=1e-6)
        gap = np.cumsum(y, axis=0) - np.cumsum(x, axis=0)
        assert np.max(np.abs(gap)) <= 0.5 * lsb * (1 + 1e-9)
        assert np.max(np.abs(y - x)) > 0.1 * lsb  # it did quantise


def test_accelerometer_and_gyro_drift_have_their_sizes() -> None:
    n = NoiseModel(0.0, 0.0, 1e-5, 5.0, accel_bias_instability_mps2=2e-4,
                   accel_bias_corr_time_s=2.0)
    m = _model(noise=n, rate=50.0)
    base = _model(rate=50.0)
    _, dth, dv = m.generate(60_000)  # 1200 s: hundreds of correlation times
    _, dth0, dv0 = base.generate(60_000)
    b_g = (dth - dth0) * 50.0
    b_a = (dv - dv0) * 50.0
    assert np.std(b_g) == pytest.approx(1e-5, rel=0.15)
    assert np.std(b_a) == pytest.approx(2e-4, rel=0.15)
    lag = 100  # 2 s: one correlation time of the accelerometer drift
    r = np.mean(b_a[lag:, 0] * b_a[:-lag, 0]) / np.var(b_a[:, 0])
    assert r == pytest.approx(np.exp(-1.0), abs=0.12)


def test_bias_ramps_with_the_temperature() -> None:
    th = ThermalModel(20.0, 40.0, 100.0, np.array([1e-6, 0, 0]), np.array([0, 0, 1e-4]))
    m = _model(ImuErrors(thermal=th))
    base = _model()
    _, dth, dv = m.generate(30_000)  # 300 s
    t, dth0, dv0 = base.generate(30_000)
    temp = th.temperature_c(t - 0.005)
    np.testing.assert_allclose((dth - dth0)[:, 0] * 100.0, 1e-6 * (temp - 20.0), atol=1e-12)
    np.testing.assert_allclose((dv - dv0)[:, 2] * 100.0, 1e-4 * (temp - 20.0), atol=1e-10)
    assert m.temperature_c(np.array([0.0, 1e6])) == pytest.approx([20.0, 40.0])


def test_grade_presets_and_the_truth_record_the_effects(tmp_path: Path) -> None:
    for g in GRADES.values():
        assert g.g_sensitivity_deg_h_g >= 0 and g.accel_bias_instability_mps2 > 0
        assert g.quantization.gyro_rad > 0 and g.quantization.accel_mps > 0
    assert GRADES["tactical"].g_sensitivity_deg_h_g == 1.0  # docs/srt-math.md section 11
    cfg = ScenarioConfig.realistic("mems", 4, sample_rate_hz=50.0, sequences=("7",),
                                   temperature_ramp_c=5.0)
    _, truth = simulate_run(cfg)
    assert set(truth["g_sensitivity"]) == set(G_NAMES)
    gs = np.array(list(truth["g_sensitivity_deg_h_g"].values()))
    assert 1.0 < np.std(gs) < 40.0  # the grade's 10 deg/h/g
    assert truth["noise"]["accel_bias_instability_mps2"] > 0
    assert truth["quantization"] == GRADES["mems"].quantization.as_dict()
    assert truth["thermal"]["end_c"] == pytest.approx(30.0)
    # Without the options the unit and its noise are what they were.
    _, plain_truth = simulate_run(ScenarioConfig(grade="mems", seed=4, sample_rate_hz=50.0,
                                                     sequences=("7",)))
    assert "g_sensitivity" not in plain_truth and plain_truth["quantization"] is None
    assert plain_truth["errors"] == truth["errors"]
    # The simulate command writes the same truth.
    out = tmp_path / "r.npz"
    r = subprocess.run([sys.executable, "-m", "station.cli", "simulate", "--out", str(out),
                        "--grade", "tactical", "--sequences", "7", "--sample-rate", "50",
                        "--g-sensitivity", "grade", "--accel-drift", "--quantization",
                        "--truth-out", str(tmp_path / "t.json"), "--json"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    t = json.loads((tmp_path / "t.json").read_text())
    assert set(t["g_sensitivity"]) == set(G_NAMES) and t["quantization"] is not None
    assert json.loads(r.stdout)["effects"]["g_sensitivity"] is True
