"""Noise figures from the stationary windows (issue 10 item 5): Allan deviation with IEEE
Std 952 conventions (docs/srt-math-extensions.md eqs. [24]-[26])."""

from __future__ import annotations

import numpy as np
import pytest

from station.sim.physics.imu_model import Quantizer
from station.srt.noise import BI_FACTOR, allan_deviation, noise_figures

DT = 0.01
ARW = np.radians(0.15) / 60.0  # rad/sqrt(s)
VRW = 0.06 / 60.0  # m/s/sqrt(s)


def _windows(rng: np.random.Generator, density: float, n_windows: int = 34, n: int = 1000,
             offset: float = 0.0) -> list[np.ndarray]:
    return [density * np.sqrt(DT) * rng.standard_normal((n, 3)) + offset * DT
            for _ in range(n_windows)]


def test_white_noise_gives_the_minus_half_slope() -> None:
    """For white rate noise of density N the Allan deviation is N / sqrt(tau), pooled over
    windows (each contributes the clusters it holds twice); constant rates drop out."""
    rng = np.random.default_rng(1)
    curve = allan_deviation(_windows(rng, ARW, offset=7e-5), DT)
    expected = ARW / np.sqrt(curve.tau)
    short = curve.tau <= 1.0  # many cluster pairs: a tight estimate
    np.testing.assert_allclose(curve.adev[short], np.broadcast_to(expected[short, None],
                                                                   curve.adev[short].shape),
                               rtol=0.06)
    assert curve.tau[-1] == pytest.approx(5.0)  # half a 10 s window


def test_noise_figures_read_the_random_walks_through_quantisation() -> None:
    rng = np.random.default_rng(2)
    qg, qa = Quantizer(2e-7), Quantizer(5e-6)  # residual carried, as an integrating IMU
    gyro = [qg(w) for w in _windows(rng, ARW, offset=1e-5)]
    accel = [qa(w) for w in _windows(rng, VRW, offset=9.8)]
    fig = noise_figures(gyro, accel, DT)
    np.testing.assert_allclose(fig.arw_deg_rt_h, 0.15, rtol=0.05)
    np.testing.assert_allclose(fig.vrw_mps_rt_h, 0.06, rtol=0.05)
    # 10 s windows cannot reach the bias-instability floor of white noise: a bound.
    assert fig.gyro_bias_instability_bound and fig.accel_bias_instability_bound
    bound = fig.gyro.adev.min(axis=0) / BI_FACTOR * np.degrees(1.0) * 3600.0
    np.testing.assert_allclose(fig.gyro_bias_instability_deg_h, bound)
    d = fig.as_dict()
    assert set(d["arw_deg_rt_h"]) == {"x", "y", "z"}
    assert {"vrw_mps_rt_h", "gyro_bias_instability_deg_h", "accel_bias_instability_ug"} <= set(d)


def test_a_floor_within_the_data_is_read_as_bias_instability() -> None:
    """White noise plus a random walk of the rate: the curve turns up within a long
    stationary segment, so its minimum is a floor, not a bound."""
    rng = np.random.default_rng(3)
    n = 200_000
    white = ARW * np.sqrt(DT) * rng.standard_normal((n, 3))
    walk = np.cumsum(1e-6 * np.sqrt(DT) * rng.standard_normal((n, 3)), axis=0) * DT
    fig = noise_figures([white + walk], [white], DT)
    assert not fig.gyro_bias_instability_bound
    # The floor of white noise N and rate random walk K: sqrt(2 N K / sqrt(3)) at
    # tau = sqrt(3) N / K, read as B = floor / 0.664.
    n_w, k_w = ARW, 1e-6
    floor = np.sqrt(2.0 * n_w * k_w / np.sqrt(3.0)) / BI_FACTOR * np.degrees(1.0) * 3600.0
    # (the minimum of a noisy curve reads low: one 2000 s record gives ~25 pairs there)
    np.testing.assert_allclose(fig.gyro_bias_instability_deg_h, floor, rtol=0.35)
    np.testing.assert_allclose(fig.arw_deg_rt_h, 0.15, rtol=0.05)
