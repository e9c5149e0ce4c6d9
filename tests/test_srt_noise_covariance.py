"""The measurement noise covariance (linearisation.noise_covariance) against Monte Carlo.

A real Table 1 sequence, noise-free and without sensor or fixture errors, gets fresh white
gyro and accelerometer noise in every trial and is measured as processing measures it
(eq. [1]; the trials reuse the first measurement's windows and noise model, as the later
passes of the iteration do, which computes the measurements exactly as the first pass);
the scatter of the four measurements over the trials must be the covariance that `measure`
reports for that noise (given as known noise, so that it does not depend on the trial).
The gyro noise reaches dA_H through the attitude and, when the gyro bias is estimated from
the start window, through that estimate's leverage too.
"""

from __future__ import annotations

import numpy as np
import pytest

from station.recording import Recording
from station.sim.physics.scenario import ScenarioConfig, simulate_run
from station.srt.measurements import (
    MeasureOptions,
    NoiseInput,
    SequenceMeasurement,
    SoFar,
    measure,
)

#: Bound in standard errors of the Monte Carlo statistics (see tests/test_srt_solver.py).
Z = 5.0
SIG_GYRO = 1e-6  # rad per increment: attitude random walk of 7 urad over a 50 s sequence
SIG_ACCEL = 1e-4  # m/s per increment


@pytest.fixture(scope="module")
def clean() -> Recording:
    """Sequences 13 and 6 of Table 1, noise-free, no sensor errors, a perfect fixture."""
    cfg = ScenarioConfig(grade="navigation", noise=False, errors={}, gyro_bias_radps=(0, 0, 0),
                         fixture_error_rad=0.0, sequences=("13", "6"), sample_rate_hz=50.0,
                         window_s=2.0, settle_s=0.5)
    rec, _ = simulate_run(cfg)
    return rec


def _measure(rec: Recording, i: int, dtheta: np.ndarray, dv: np.ndarray,
             options: MeasureOptions, noise: tuple[float, float],
             reuse: SequenceMeasurement | None = None) -> SequenceMeasurement:
    s = rec.sequences[i]
    return measure(s.key, s.spec, s.t, dtheta, dv, s.start_window_s, s.end_window_s, rec.site,
                   options, NoiseInput(0.0, noise), SoFar(reuse=reuse))


def _monte_carlo(rec: Recording, i: int, options: MeasureOptions, sig_gyro: float,
                 sig_accel: float, trials: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(trials, 4) measurement vectors with fresh noise, and the predicted covariance."""
    s = rec.sequences[i]
    first = _measure(rec, i, s.dtheta, s.dv, options, (sig_gyro, sig_accel))
    rng = np.random.default_rng(seed)
    vectors = []
    for _ in range(trials):
        dth = s.dtheta + sig_gyro * rng.normal(size=s.dtheta.shape)
        dv = s.dv + sig_accel * rng.normal(size=s.dv.shape)
        vectors.append(_measure(rec, i, dth, dv, options, (sig_gyro, sig_accel), first).vector)
    return np.array(vectors), first.cov


def _assert_scatter_is(vectors: np.ndarray, truth: np.ndarray, cov: np.ndarray) -> None:
    k, n = vectors.shape
    d = vectors - truth
    li = np.linalg.inv(np.linalg.cholesky(cov))
    w = li @ (d.T @ d / k) @ li.T  # the identity if the scatter is `cov`
    # the overall size (a 10 % error in sigma moves it by 0.2), then each element
    assert abs(np.trace(w) / n - 1.0) < Z * np.sqrt(2.0 / (k * n)), np.diag(w)
    assert np.all(np.abs(np.diag(w) - 1.0) < Z * np.sqrt(2.0 / k)), np.diag(w)
    assert np.all(np.abs(w - np.diag(np.diag(w))) < Z / np.sqrt(k)), w


@pytest.mark.parametrize(("bias_mode", "trials"), [("start_window", 1000), ("none", 600)])
def test_gyro_noise_through_the_attitude(clean: Recording, bias_mode: str, trials: int) -> None:
    options = MeasureOptions(gyro_bias=bias_mode, heading="sequence", heading_sigma_rad=0.0)
    s = clean.sequences[0]
    truth = _measure(clean, 0, s.dtheta, s.dv, options, (SIG_GYRO, 0.0)).vector
    assert np.max(np.abs(truth)) < 1e-12  # noise-free, error-free data measure zero
    vectors, cov = _monte_carlo(clean, 0, options, SIG_GYRO, 0.0, trials, seed=7)
    # Gyro noise moves dA_H (g times the attitude error); the downs g - |a| only at
    # second order, and the covariance says zero for them.
    assert np.all(cov[2:, 2:] == 0.0)
    assert np.max(np.std(vectors[:, 2:], axis=0)) < 1e-3 * np.min(np.std(vectors[:, :2], axis=0))
    _assert_scatter_is(vectors[:, :2], truth[:2], cov[:2, :2])


def test_gyro_bias_estimate_adds_its_leverage(clean: Recording) -> None:
    # Estimating the gyro bias from the start window feeds that window's gyro noise into
    # the whole sequence: the predicted (and, above, the Monte Carlo) variance grows.
    s = clean.sequences[0]
    est, none = (
        _measure(clean, 0, s.dtheta, s.dv,
                 MeasureOptions(gyro_bias=mode, heading="sequence", heading_sigma_rad=0.0),
                 (SIG_GYRO, 0.0)).cov
        for mode in ("start_window", "none"))
    assert np.all(np.diag(est)[:2] > 1.5 * np.diag(none)[:2])


def test_accelerometer_noise_through_the_window_averages(clean: Recording) -> None:
    options = MeasureOptions(gyro_bias="start_window", heading="sequence", heading_sigma_rad=0.0)
    s = clean.sequences[0]
    truth = _measure(clean, 0, s.dtheta, s.dv, options, (0.0, SIG_ACCEL)).vector
    vectors, cov = _monte_carlo(clean, 0, options, 0.0, SIG_ACCEL, 600, seed=9)
    _assert_scatter_is(vectors, truth, cov)


def test_gyro_and_accelerometer_noise_together(clean: Recording) -> None:
    # Sequence 6 (eight turns, 45 s between the windows): both noises, of comparable
    # effect on dA_H; the accelerometer noise alone sets the downs.
    options = MeasureOptions(gyro_bias="start_window", heading="sequence", heading_sigma_rad=0.0)
    s = clean.sequences[1]
    truth = _measure(clean, 1, s.dtheta, s.dv, options, (SIG_GYRO, SIG_ACCEL)).vector
    vectors, cov = _monte_carlo(clean, 1, options, SIG_GYRO, SIG_ACCEL, 600, seed=8)
    _assert_scatter_is(vectors, truth, cov)
    gyro_only = _measure(clean, 1, s.dtheta, s.dv, options, (SIG_GYRO, 0.0)).cov
    share = np.diag(gyro_only)[:2] / np.diag(cov)[:2]
    assert np.all((share > 0.2) & (share < 0.8))  # both terms are tested here
