"""Honest outside the ideal (issue 10 items 2, 3 and 5): unmodelled gyro g-sensitivity,
the g-sensitivity group, and a realistic sensor with every effect at once."""

from __future__ import annotations

import numpy as np
import pytest

from station.sim.physics.scenario import ScenarioConfig, simulate_run
from station.srt.params import ALL_GROUPS, DEG_H_G, G_NAMES, GROUP_OF, PARAM_NAMES
from station.srt.pipeline import ProcessingOptions, SequenceData, process

G = 9.80665


def _data(rec) -> list[SequenceData]:
    return [SequenceData(s.key, s.spec, s.t, s.dtheta, s.dv, s.start_window_s, s.end_window_s,
                         s.rate_dps) for s in rec.sequences]


def _unit(seed: int, size: float, bias_mps2: float, gs_deg_h_g: float):
    """Noise-free unit with errors of the given size and a g-sensitivity whose 9 elements
    are +/- 0.5..1 times gs_deg_h_g, on a 1 mrad fixture."""
    rng = np.random.default_rng(seed)
    errors = {n: float(rng.normal(0, bias_mps2 if n in ("lx", "ly", "lz") else size))
              for n in PARAM_NAMES}
    gs = {n: float(rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 1.0) * gs_deg_h_g * DEG_H_G)
          for n in G_NAMES}
    cfg = ScenarioConfig(grade="tactical", seed=seed, noise=False, errors=errors,
                         gyro_bias_radps=tuple(np.radians([3.0, -4.0, 5.0]) / 3600.0),
                         g_sensitivity=gs, sample_rate_hz=100.0)
    rec, truth = simulate_run(cfg)
    return _data(rec), rec.site, {**truth["errors"], **truth["g_sensitivity"]}


def _errors(res, truth) -> tuple[list[str], np.ndarray, np.ndarray]:
    names = list(res.errors)
    scale = np.array([GROUP_OF[n].display_scale for n in names])
    err = (np.array([res.errors[n] for n in names]) - np.array([truth[n] for n in names])) / scale
    sig = np.array([res.sigma[n] for n in names]) / scale
    return names, err, sig


@pytest.mark.parametrize("gs", [1.0, 10.0])
def test_unmodelled_g_sensitivity_says_the_fit_is_inconsistent_and_widens_sigma(gs) -> None:
    data, site, truth = _unit(1, 1e-4, 1e-3 * G, gs)
    res = process(data, site, ProcessingOptions())
    names, err, sig = _errors(res, truth)
    assert not res.consistent and res.p_value < 1e-3 and res.sigma_scale > 1.0
    assert res.birge_ratio > 1.0
    assert float(np.sqrt(np.mean((err / sig) ** 2))) <= 1.6
    assert all(res.sigma_noise_model[n] <= res.sigma[n] for n in names)
    assert any("g-sensitivity the model lacks" in w for w in res.warnings)


@pytest.mark.parametrize(("gs", "size", "bias", "limit"), [
    (1.0, 1e-4, 1e-3 * G, 2.0),  # tactical
    (10.0, 1e-4, 1e-3 * G, 2.0),
    (30.0, 2e-3, 20e-3 * G, 3.0),  # MEMS-size errors
])
def test_the_g_sensitivity_group_recovers_the_unit(gs, size, bias, limit) -> None:
    data, site, truth = _unit(2, size, bias, gs)
    res = process(data, site, ProcessingOptions(g_sensitivity=True))
    assert res.converged, res.stop_reason
    names, err, _ = _errors(res, truth)
    for n, e in zip(names, err, strict=True):
        assert abs(e) <= (0.05 if n in G_NAMES else limit), f"{n}: {e:.4f}"


def test_a_realistic_sensor_has_honest_sigmas_and_its_noise_figures() -> None:
    """ARW 0.15 deg/sqrt(h), VRW 0.06 m/s/sqrt(h) (the mems grade) with gyro and
    accelerometer Gauss-Markov drift, 10 deg/h/g g-sensitivity and output quantisation,
    processed with the g-sensitivity group: over 30 seeds rms(error / sigma) per group lies
    in [0.7, 1.5], and every unit's ARW and VRW within 15 % of the simulated ones."""
    ratios = []
    for seed in range(30):
        cfg = ScenarioConfig.realistic("mems", 2000 + seed, sample_rate_hz=100.0)
        rec, truth = simulate_run(cfg)
        res = process(_data(rec), rec.site, ProcessingOptions(max_iterations=4,
                                                              g_sensitivity=True))
        names, err, sig = _errors(res, {**truth["errors"], **truth["g_sensitivity"]})
        ratios.append(err / sig)
        noise = truth["noise"]
        np.testing.assert_allclose(res.noise.arw_deg_rt_h,
                                   np.degrees(noise["arw_rad_per_sqrt_s"]) * 60.0, rtol=0.15)
        np.testing.assert_allclose(res.noise.vrw_mps_rt_h, noise["vrw_mps_per_sqrt_s"] * 60.0,
                                   rtol=0.15)
    r = np.array(ratios)
    for group in ALL_GROUPS:
        rms = float(np.sqrt(np.mean(r[:, [names.index(n) for n in group.names]] ** 2)))
        assert 0.7 <= rms <= 1.5, f"{group.key}: rms(error/sigma) = {rms:.2f}"
