"""Noise figures of a unit from its stationary data: Allan deviation (IEEE Std 952 / 1554
conventions, docs/srt-math.md section 11; docs/srt-math-extensions.md eqs. [24]-[26]).

The overlapping Allan variance of rate samples y at interval h over clusters of m samples
(tau = m h) is computed from the integrated output theta (the angle or velocity itself):

    sigma^2(tau) = sum_k (theta_{k+2m} - 2 theta_{k+m} + theta_k)^2 / (2 tau^2 (N - 2m + 1))

pooled over several stationary windows (the sums and counts add; a window contributes to
the cluster lengths it holds at least twice). The curve is fitted by non-negative least
squares with the standard terms, quantisation Q, white noise N (angle / velocity random
walk), bias instability B, rate random walk K:

    sigma^2(tau) = 3 Q^2 / tau^2 + N^2 / tau + (2 ln 2 / pi) B^2 + K^2 tau / 3

weighted by the estimate's own uncertainty. N is the random walk (the -1/2 slope line read
at tau = 1 s); the bias instability B is the minimum of the measured curve divided by
sqrt(2 ln 2 / pi), a floor when the curve turns up within the data and an upper bound when
the windows are too short to reach it (`bias_instability_bound`). Pure functions on arrays.
"""

from __future__ import annotations

from collections.abc import Sequence as SeqType
from dataclasses import dataclass
from itertools import combinations
from typing import Any

import numpy as np

from station.srt.params import G0

#: Shortest cluster of the Allan deviation, s (shorter ones add work, not figures).
MIN_CLUSTER_S = 0.005
#: Fewest (roughly independent) cluster pairs behind a point of the curve.
MIN_PAIRS = 3.0
#: sqrt(2 ln 2 / pi): the flat floor of the Allan deviation per unit bias instability.
BI_FACTOR = float(np.sqrt(2.0 * np.log(2.0) / np.pi))
_AXES = "xyz"
_DEG = 180.0 / np.pi


@dataclass(frozen=True)
class AllanCurve:
    """Pooled overlapping Allan deviation of one triad.

    tau : (K,) s.  adev : (K, 3) per axis, in the rate unit of the input (rad/s, m/s^2).
    count : (K,) independent-ish cluster pairs behind each point (N / m summed over windows).
    fit : (4, 3) the fitted coefficients [Q, N, B, K] per axis (see the module docstring).
    """

    tau: np.ndarray
    adev: np.ndarray
    count: np.ndarray
    fit: np.ndarray

    def model(self, tau: np.ndarray) -> np.ndarray:
        """The fitted curve at tau (K,), shape (K, 3)."""
        tau = np.asarray(tau, dtype=float)
        return np.sqrt(_design(tau) @ (self.fit**2))

    def random_walk(self) -> np.ndarray:
        """N per axis (3,): rate unit times sqrt(s), i.e. the -1/2 line at tau = 1 s."""
        return self.fit[1].copy()

    def bias_instability_bound(self) -> tuple[np.ndarray, bool]:
        """(B (3,), reached): the minimum of the curve over sqrt(2 ln 2 / pi) [26], and
        whether the curve turns up within the data on every axis (a floor); if not, the
        windows are too short to reach it and B is an upper bound."""
        i_min = np.argmin(self.adev, axis=0)
        reached = bool(np.all(i_min < self.tau.size - 1)) and self.tau.size > 2
        return np.min(self.adev, axis=0) / BI_FACTOR, reached

    def as_dict(self) -> dict[str, Any]:
        return {"tau_s": self.tau.tolist(),
                "adev": {a: self.adev[:, i].tolist() for i, a in enumerate(_AXES)}}


def _design(tau: np.ndarray) -> np.ndarray:
    return np.column_stack([3.0 / tau**2, 1.0 / tau, np.full(tau.shape, BI_FACTOR**2),
                            tau / 3.0])


def cluster_sizes(n_max: int, per_decade: int = 8) -> np.ndarray:
    """Log-spaced cluster lengths m from 1 to n_max // 2 (unique integers)."""
    top = max(1, n_max // 2)
    m = np.unique(np.round(np.logspace(0, np.log10(top), max(2, int(
        per_decade * np.log10(top)) + 1))).astype(int))
    return m[m >= 1]


def allan_deviation(segments: SeqType[np.ndarray], dt: float,
                    per_decade: int = 6) -> AllanCurve:
    """Pooled overlapping Allan deviation of increments.

    segments : stationary windows, each (N_i, 3) increments (angle rad or velocity m/s)
        over intervals dt (s); the rate is increment / dt.
    """
    segs = [np.asarray(s, dtype=float) for s in segments if np.asarray(s).shape[0] >= 3]
    if not segs:
        raise ValueError("no stationary window long enough for an Allan deviation")
    # The shortest cluster is MIN_CLUSTER_S (or one sample): the integrated output is read
    # every `f` samples, which leaves every longer cluster's estimate as it was.
    f = max(1, int(MIN_CLUSTER_S / dt))
    thetas = [np.vstack([np.zeros((1, 3)), np.cumsum(s - s.mean(axis=0), axis=0)])[::f]
              for s in segs]
    dt = dt * f
    n_max = max(th.shape[0] - 1 for th in thetas)
    ms = cluster_sizes(n_max, per_decade)
    sums = np.zeros((ms.size, 3))
    counts = np.zeros(ms.size)
    pairs = np.zeros(ms.size)
    for i, m in enumerate(ms):
        # Cluster pairs start every `step` samples: fully overlapping for short clusters,
        # a third of a cluster apart for long ones (the same estimate for a fraction of the
        # work: neighbouring pairs that overlap by more are nearly the same pair).
        step = max(1, m // 3)
        for th in thetas:
            n = th.shape[0] - 1
            if n < 2 * m:
                continue
            d = th[2 * m :: step] - 2.0 * th[m : n + 1 - m : step] + th[: n + 1 - 2 * m : step]
            sums[i] += np.sum(d * d, axis=0)
            counts[i] += d.shape[0]
            pairs[i] += n / m - 1.0
    ok = pairs >= MIN_PAIRS  # a point from fewer cluster pairs is too noisy to read
    if not np.any(ok):
        ok = counts > 0
    ms, sums, counts, pairs = ms[ok], sums[ok], counts[ok], pairs[ok]
    tau = ms * dt
    avar = sums / (2.0 * tau[:, None] ** 2 * counts[:, None])
    # Weighted non-negative fit of the variance: the relative error of each point is about
    # 1 / sqrt(pairs), so each equation is divided by avar / sqrt(pairs).
    a = _design(tau)
    fit = np.zeros((4, 3))
    for ax in range(3):
        w = np.sqrt(np.maximum(pairs, 1.0)) / np.maximum(avar[:, ax], 1e-300)
        fit[:, ax] = np.sqrt(_nnls(a * w[:, None], avar[:, ax] * w))
    return AllanCurve(tau, np.sqrt(avar), pairs, fit)


def _nnls(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """min |a x - b| with x >= 0, for the few columns of the model [25]: the optimum is the
    unconstrained fit on its support, so the best fit with non-negative coefficients over
    every subset of the columns is it (exact, and no scipy.optimize at start-up)."""
    n = a.shape[1]
    best, best_r = np.zeros(n), float(b @ b)
    for k in range(1, n + 1):
        for cols in combinations(range(n), k):
            x, *_ = np.linalg.lstsq(a[:, cols], b, rcond=None)
            if np.all(x >= 0):
                r = float(np.sum((a[:, cols] @ x - b) ** 2))
                if r < best_r:
                    best, best_r = np.zeros(n), r
                    best[list(cols)] = x
    return best


@dataclass(frozen=True)
class NoiseFigures:
    """Noise figures of one unit (IEEE 952 conventions), per axis x, y, z.

    arw_deg_rt_h : gyro angle random walk, deg/sqrt(h).  vrw_mps_rt_h : accelerometer
    velocity random walk, m/s/sqrt(h).  gyro_bias_instability_deg_h,
    accel_bias_instability_ug : bias instabilities (upper bounds when `*_bound` is True:
    the windows are too short to reach the flat floor).  max_cluster_s : the longest
    cluster the windows allow.
    """

    arw_deg_rt_h: np.ndarray
    vrw_mps_rt_h: np.ndarray
    gyro_bias_instability_deg_h: np.ndarray
    accel_bias_instability_ug: np.ndarray
    gyro_bias_instability_bound: bool
    accel_bias_instability_bound: bool
    max_cluster_s: float
    gyro: AllanCurve
    accel: AllanCurve

    def as_dict(self) -> dict[str, Any]:
        """The `noise` object of `process --json` (docs/formats.md)."""

        def xyz(v: np.ndarray) -> dict[str, float]:
            return {a: float(v[i]) for i, a in enumerate(_AXES)}

        return {
            "arw_deg_rt_h": xyz(self.arw_deg_rt_h),
            "vrw_mps_rt_h": xyz(self.vrw_mps_rt_h),
            "gyro_bias_instability_deg_h": xyz(self.gyro_bias_instability_deg_h),
            "accel_bias_instability_ug": xyz(self.accel_bias_instability_ug),
            "gyro_bias_instability_is_bound": self.gyro_bias_instability_bound,
            "accel_bias_instability_is_bound": self.accel_bias_instability_bound,
            "max_cluster_s": self.max_cluster_s,
            "allan": {"gyro_radps": self.gyro.as_dict(), "accel_mps2": self.accel.as_dict()},
        }


def noise_figures(gyro_windows: SeqType[np.ndarray], accel_windows: SeqType[np.ndarray],
                  dt: float) -> NoiseFigures:
    """Noise figures from stationary windows of raw increments.

    gyro_windows, accel_windows : each window (N_i, 3), angle increments (rad) and velocity
        increments (m/s) over intervals dt (s), the unit at rest (constant rates, such as
        earth rate, gravity and biases, drop out of the Allan variance).
    """
    g = allan_deviation(gyro_windows, dt)
    a = allan_deviation(accel_windows, dt)
    g_bi, g_reached = g.bias_instability_bound()
    a_bi, a_reached = a.bias_instability_bound()
    return NoiseFigures(
        arw_deg_rt_h=g.random_walk() * _DEG * 60.0,  # rad/sqrt(s) -> deg/sqrt(h)
        vrw_mps_rt_h=a.random_walk() * 60.0,  # m/s/sqrt(s) -> m/s/sqrt(h)
        gyro_bias_instability_deg_h=g_bi * _DEG * 3600.0,
        accel_bias_instability_ug=a_bi / (1e-6 * G0),
        gyro_bias_instability_bound=not g_reached,
        accel_bias_instability_bound=not a_reached,
        max_cluster_s=float(max(g.tau[-1], a.tau[-1])),
        gyro=g, accel=a,
    )
