"""Accuracy analysis for test design (issue 2 item 8).

For a chosen set of sequences, window length, settle time, rotation rate and acceleration
and a sensor noise level, predict the one-sigma uncertainty of each of the 24 parameters:
the same measurement, noise and solver code as processing, run on the nominal motion, so an
engineer can shorten a test and see what it costs before running it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np

from station.srt.earth import Site
from station.srt.gyro_bias import SequenceTiming
from station.srt.measurements import MeasureOptions, measure
from station.srt.observability import Observability, held_prior_sigma, structural
from station.srt.params import names_for
from station.srt.rotation import axis_angle
from station.srt.sequences import Sequence
from station.srt.system import HeadingModel, RunModel, orientation_key, solve_measurements


@dataclass(frozen=True)
class NoiseSpec:
    """White sensor noise: gyro angle random walk (rad/sqrt(s)) and accelerometer velocity
    random walk (m/s/sqrt(s))."""

    arw_rad_per_sqrt_s: float
    vrw_mps_per_sqrt_s: float


@dataclass(frozen=True)
class TestPlan:
    """Timing of a run. rate_dps/accel_dps2: fixture rotation profile; window_s: each
    averaging window; settle_s: stillness after each rotation; repeats: how often the set
    of sequences is run."""

    sequences: tuple[Sequence, ...]
    window_s: float = 10.0
    settle_s: float = 2.0
    rate_dps: float = 30.0
    accel_dps2: float = 60.0
    repeats: int = 1
    sample_rate_hz: float = 100.0
    move_s: float = 5.0  # fixture move between sequences, s, counted in the duration only

    def __post_init__(self) -> None:
        if not self.sequences:
            raise ValueError("a test plan needs at least one sequence")
        for name in ("window_s", "rate_dps", "accel_dps2", "sample_rate_hz"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"{name} must be positive")
        if self.settle_s < 0 or self.repeats < 1:
            raise ValueError("settle_s must be >= 0 and repeats >= 1")


def rotation_profile(angle_rad: float, rate_rps: float, accel_rps2: float,
                     dt: float) -> np.ndarray:
    """Angle at each sample end of an acceleration-limited rotation, (n,) rad, ending
    exactly at angle_rad (trapezoidal, or triangular when too short to reach the rate)."""
    a = abs(angle_rad)
    t_acc = rate_rps / accel_rps2
    if a < rate_rps * t_acc:  # triangular
        t_acc = np.sqrt(a / accel_rps2)
        v = accel_rps2 * t_acc
        t_total = 2 * t_acc
    else:
        v = rate_rps
        t_total = a / v + t_acc
    n = max(int(np.ceil(t_total / dt)), 1)
    t = np.minimum(np.arange(1, n + 1) * dt, t_total)
    t_dec = t_total - t_acc
    pos = np.where(
        t < t_acc, 0.5 * accel_rps2 * t**2,
        np.where(t < t_dec, 0.5 * accel_rps2 * t_acc**2 + v * (t - t_acc),
                 a - 0.5 * accel_rps2 * (t_total - t) ** 2),
    )
    pos[-1] = a
    return np.sign(angle_rad) * pos


def nominal_data(seq: Sequence, plan: TestPlan, g: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[float, float],
                            tuple[float, float]]:
    """Noise-free increments of a perfect IMU on a perfect fixture (no earth rate):
    t (N,), dtheta (N, 3), dv (N, 3), start and end windows."""
    dt = 1.0 / plan.sample_rate_hz
    n_win = round(plan.window_s / dt)
    n_set = round(plan.settle_s / dt)
    f0 = -g * seq.u_down_start()
    dth = [np.zeros((n_win, 3))]
    cs = [np.repeat(np.eye(3)[None], n_win, axis=0)]
    c = np.eye(3)
    for r in seq.rotations:
        ang = rotation_profile(r.theta, np.deg2rad(plan.rate_dps), np.deg2rad(plan.accel_dps2), dt)
        inc = np.diff(np.concatenate([[0.0], ang]))
        dth.append(np.outer(inc, r.u))
        cs.append(c @ axis_angle(np.tile(r.u, (ang.size, 1)), ang))
        c = c @ axis_angle(r.u, r.theta)
        dth.append(np.zeros((n_set, 3)))
        cs.append(np.repeat(c[None], n_set, axis=0))
    dth.append(np.zeros((n_win, 3)))
    cs.append(np.repeat(c[None], n_win, axis=0))
    dtheta = np.concatenate(dth)
    cc = np.concatenate(cs)
    dv = np.einsum("kji,j->ki", cc, f0) * dt  # f^B = C^T f^BStrt
    n = dtheta.shape[0]
    t = np.arange(1, n + 1) * dt
    return t, dtheta, dv, (0.0, n_win * dt), (t[-1] - n_win * dt, t[-1])


@dataclass(frozen=True)
class DesignResult:
    """Predicted sigma (SI, None where held), duration, and what the plan cannot separate:
    `unobservable` the held parameters, `observability` the structural decision with the
    confounded combinations (the same function as processing uses)."""

    sigma: dict[str, float | None]
    duration_s: float
    n_sequences: int
    unobservable: tuple[str, ...]
    observability: Observability | None = None


def sequence_duration(seq: Sequence, plan: TestPlan) -> float:
    dt = 1.0 / plan.sample_rate_hz
    rot = sum(rotation_profile(r.theta, np.deg2rad(plan.rate_dps), np.deg2rad(plan.accel_dps2),
                               dt).size * dt for r in seq.rotations)
    return 2 * plan.window_s + rot + plan.settle_s * len(seq.rotations)


def plan_timing(seq: Sequence, plan: TestPlan) -> SequenceTiming:
    """The constant-rate time line of a planned sequence (for the structural decision)."""
    return SequenceTiming.uniform(seq, float(np.deg2rad(plan.rate_dps)), plan.window_s,
                                  plan.settle_s)


def predicted_sigma(
    plan: TestPlan,
    noise: NoiseSpec,
    site: Site,
    options: MeasureOptions | None = None,
    g_sensitivity: bool = False,
    held_prior: Mapping[str, float] | None = None,
) -> DesignResult:
    """Predicted one-sigma uncertainty of each parameter for `plan` at `noise`.

    The parameters the plan cannot separate are decided as processing decides them
    (`observability.structural`) and held; their prior (`held_prior` SI by name, default
    `observability.DEFAULT_HELD_PRIOR_DISPLAY`) enters the sigma of what they are
    confounded with, as in processing (eq. [21]).
    """
    options = replace(options or MeasureOptions(), heading="solver",
                      g_sensitivity=g_sensitivity)
    g = site.g
    dt = 1.0 / plan.sample_rate_hz
    known = (np.full(3, noise.arw_rad_per_sqrt_s * np.sqrt(dt)),
             np.full(3, noise.vrw_mps_per_sqrt_s * np.sqrt(dt)))
    meas = []
    for seq in plan.sequences:
        t, dth, dv, sw, ew = nominal_data(seq, plan, g)
        meas.append(measure(seq.id, seq, t, dth, dv, sw, ew, site, options, 1e-9, known))
    meas = meas * plan.repeats
    specs = list(plan.sequences) * plan.repeats
    obs = structural(specs, g, g_sensitivity, [plan_timing(s, plan) for s in specs])
    names = names_for(g_sensitivity)
    run = RunModel(names, tuple(obs.free_index), held_prior_sigma(held_prior, names) ** 2,
                   birge=False, drift=False, drift_q=0.0, azimuth={},
                   bias_change=tuple(np.zeros(3) for _ in specs))
    # As processing does: one azimuth of the earth-rate frame per start orientation.
    heading = HeadingModel(tuple(orientation_key(s) for s in specs), options.heading_sigma_rad,
                           gyro=True)
    sol = solve_measurements(meas, specs, g, 1e-3, "data", heading, run)
    sigma = {n: (None if n in sol.fixed else float(s))
             for n, s in zip(names, sol.sigma, strict=True)}
    duration = plan.repeats * sum(sequence_duration(s, plan) + plan.move_s for s in plan.sequences)
    return DesignResult(sigma, duration, len(plan.sequences) * plan.repeats, sol.fixed, obs)
