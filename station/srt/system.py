"""The least-squares system of one run (docs/srt-math.md section 6 and
docs/srt-math-extensions.md eqs. [17]-[22]): the rows every sequence contributes, the
nuisance unknowns shared between them, and the noise-model checks that set the drift
intensity and the extra variance the data show.

Each sequence gives its four measurements and, when the end window's gyro average is used,
three gyro rows, in one block with their correlated noise. Nuisance unknowns: one azimuth of
the earth-rate frame per start orientation (prior `HeadingModel.sigma_rad`) and, in the
drift model, each sequence's gyro-bias change (random-walk prior of intensity q). Pure.
"""

from __future__ import annotations

from collections.abc import Mapping
from collections.abc import Sequence as SeqType
from dataclasses import dataclass, replace

import numpy as np

from station.srt.chisquare import chi2_sf
from station.srt.drift import drift_intensity
from station.srt.measurements import SequenceMeasurement
from station.srt.model import sequence_sensitivity
from station.srt.params import N_PARAMS, PARAM_NAMES
from station.srt.sequences import Sequence
from station.srt.solver import RowBlock, Solution, free_parameters, solve_blocks

#: Floor on the prior sigma of a sequence's gyro-bias change, rad/s (keeps its prior
#: covariance positive definite when the run shows no drift at all).
DRIFT_FLOOR_RADPS = 2e-10


@dataclass(frozen=True)
class RunModel:
    """What one pass of the processing solves with: the estimated parameter names, the free
    ones (structural observability), the prior variance of every parameter (used for the
    held ones), Birge scaling, and the drift model with the current azimuths (by start
    orientation) and bias changes (per sequence) about which the pass is linearised."""

    names: tuple[str, ...]
    free: tuple[int, ...]
    held_variance: np.ndarray
    birge: bool
    drift: bool
    drift_q: float
    azimuth: Mapping[str, float]
    bias_change: tuple[np.ndarray, ...]
    srt_extra_var: float = 0.0  # extra variance of the SRT rows ((m/s^2)^2) and of the
    z_extra_var: float = 0.0  # gyro rows ((rad/s)^2) that the scatter shows [22]


@dataclass(frozen=True)
class HeadingModel:
    """Azimuth errors of the earth-rate frame solved with the parameters: `groups` names
    the start orientation of each sequence (one unknown per distinct name), with prior
    sigma `sigma_rad`; `gyro` adds each sequence's gyro window measurement of it."""

    groups: tuple[str, ...]
    sigma_rad: float
    gyro: bool


def orientation_key(spec: Sequence) -> str:
    """Sequences with equal start angles modulo 360 deg share their start orientation."""
    return f"{spec.inner_deg % 360.0:.3f}/{spec.outer_deg % 360.0:.3f}"


def solve_measurements(
    measurements: SeqType[SequenceMeasurement],
    specs: SeqType[Sequence],
    g: float,
    alpha: float,
    sensitivity: str = "data",
    heading: HeadingModel | None = None,
    run: RunModel | None = None,
) -> Solution:
    """Weighted least squares of the residual errors over the given measurements.

    With a heading model, the azimuth errors of the earth-rate frame are solved for too,
    one per start orientation, and each sequence's end-window gyro average (its gyro rows)
    joins its four measurements in one block with their correlated noise. `run` carries
    what the processing decided for the whole run: the free parameters (structural
    observability), the held parameters' prior, the drift model and the current values of
    the nuisance unknowns; without it the parameters the data cannot separate are held by
    the data-based test of `solver.free_parameters` (the form before [21]).
    """
    if any(m.noise is None for m in measurements) and heading is not None:
        raise ValueError("a measurement has no noise model")
    names = run.names if run is not None else PARAM_NAMES
    n_p = len(names)
    groups = sorted(set(heading.groups)) if heading is not None else []
    drift = run is not None and run.drift
    n_psi = len(groups)
    q = n_psi + (3 * len(measurements) if drift else 0)
    blocks = []
    for i, m in enumerate(measurements):
        nm = m.noise
        a4 = (m.h if sensitivity == "data" else sequence_sensitivity(specs[i], g))[:, :n_p]
        b4 = np.zeros((4, q))
        cov4 = m.cov
        v_s, v_z = (run.srt_extra_var, run.z_extra_var) if run is not None else (0.0, 0.0)
        if heading is not None:
            b4[:, groups.index(heading.groups[i])] = nm.j_psi  # type: ignore[union-attr]
        if drift:
            b4[:, n_psi + 3 * i : n_psi + 3 * i + 3] = m.j_db
            if run.drift_q > 0:  # (a drift-free fit, q = 0, leaves it out)
                cov4 = cov4 + m.drift_cov  # [19]
        cov4 = cov4 + v_s * np.eye(4)  # the extra variance the scatter shows [22]
        if heading is None or not heading.gyro or m.heading_z is None:
            blocks.append(RowBlock(a4, b4, m.vector, cov4))
            continue
        # The gyro rows see the g-sensitivities (G df, eq. [17]); what they see of the 24
        # parameters (earth-rate-level effects, `measurements.gyro_row_sensitivity`) is
        # left out: it is 1e-4 of what the SRT rows see, and would calibrate the unit from
        # the earth rate whenever something the model lacks has weighed the SRT rows down.
        a3 = np.zeros((3, n_p))
        if n_p > N_PARAMS and nm.a_z is not None:  # type: ignore[union-attr]
            a3[:, N_PARAMS:] = nm.a_z[:, N_PARAMS:n_p]  # type: ignore[union-attr]
        b3 = np.zeros((3, q))
        b3[:, groups.index(heading.groups[i])] = nm.j_z  # type: ignore[union-attr]
        if drift:
            b3[:, n_psi + 3 * i : n_psi + 3 * i + 3] = m.z_db
        cov = np.zeros((7, 7))
        cov[:4, :4] = cov4
        cov[:4, 4:] = nm.cross  # type: ignore[union-attr]
        cov[4:, :4] = nm.cross.T  # type: ignore[union-attr]
        cov[4:, 4:] = np.diag(nm.var_z + v_z)  # type: ignore[union-attr]
        blocks.append(RowBlock(np.vstack([a4, a3]), np.vstack([b4, b3]),
                               np.concatenate([m.vector, m.heading_z]), cov))
    prior = np.zeros((q, q))
    prior_y = np.zeros(q)
    if heading is not None:
        prior[:n_psi, :n_psi] = np.eye(n_psi) * heading.sigma_rad**2
    if run is not None:
        prior_y[:n_psi] = [-run.azimuth.get(k, 0.0) for k in groups]
        if drift:
            for i, m in enumerate(measurements):
                var = run.drift_q * m.noise.span_s + DRIFT_FLOOR_RADPS**2  # type: ignore[union-attr]
                j = n_psi + 3 * i
                prior[j : j + 3, j : j + 3] = np.eye(3) * var
                prior_y[j : j + 3] = -run.bias_change[i]
        return solve_blocks(blocks, run.free, alpha, prior, prior_y, run.held_variance,
                            run.birge, names)
    h = np.vstack([b.a[:4] for b in blocks])
    return solve_blocks(blocks, free_parameters(h), alpha, prior, prior_y, birge=False)


def next_linearisation(run: RunModel, sol: Solution, heading: HeadingModel | None
                        ) -> RunModel:
    """The azimuths and bias changes the next pass linearises about."""
    if sol.nuisance is None:
        return run
    azimuth = dict(run.azimuth)
    groups = sorted(set(heading.groups)) if heading is not None else []
    for key, d_psi in zip(groups, sol.nuisance[: len(groups)], strict=True):
        azimuth[key] = azimuth.get(key, 0.0) + float(d_psi)
    bias_change = run.bias_change
    if run.drift:
        d = sol.nuisance[len(groups) :].reshape(-1, 3)
        bias_change = tuple(b + di for b, di in zip(run.bias_change, d, strict=True))
    return replace(run, azimuth=azimuth, bias_change=bias_change)


def drift_from_gyro_rows(sol0: Solution, run: RunModel, heading: HeadingModel | None,
                     meas: SeqType[SequenceMeasurement]) -> float:
    """The random-walk intensity q of the gyro bias (eq. [20]) from a fit that holds every
    bias change at zero (`sol0`): what each sequence's gyro rows then leave unexplained by
    the parameters and azimuths is its bias change (plus white noise)."""
    unexplained, r0 = [], 0
    for m in meas:
        rows = 7 if heading is not None and heading.gyro and m.heading_z is not None else 4
        if rows == 7:
            r = sol0.residuals[r0 + 4 : r0 + 7]
            if m.noise is not None and m.noise.a_z is not None:  # what the update does to
                r = r - m.noise.a_z[:, :N_PARAMS] @ sol0.x[:N_PARAMS]  # the earth rate seen
            unexplained.append(r)
        r0 += rows
    if not unexplained:
        return 0.0
    return drift_intensity(unexplained, [m.noise.var_z for m in meas],  # type: ignore[union-attr]
                           [m.noise.span_s for m in meas])  # type: ignore[union-attr]


Residuals = list[tuple[np.ndarray, np.ndarray]]  # (residuals, covariance) per block


def _row_blocks(run: RunModel, heading: HeadingModel | None,
                meas: SeqType[SequenceMeasurement], sol: Solution
                ) -> tuple[Residuals, Residuals]:
    """Per sequence (residuals, noise covariance without the extra variance) of the SRT
    rows and of the gyro rows of a solution."""
    srt, gyro, r0 = [], [], 0
    for m in meas:
        cov4 = m.cov + (m.drift_cov if run.drift and run.drift_q > 0 else 0.0)
        srt.append((sol.residuals[r0 : r0 + 4], cov4))
        r0 += 4
        if heading is not None and heading.gyro and m.heading_z is not None:
            gyro.append((sol.residuals[r0 : r0 + 3], np.diag(m.noise.var_z)))  # type: ignore[union-attr]
            r0 += 3
    return srt, gyro


def _chi2_with(blocks: SeqType[tuple[np.ndarray, np.ndarray]], v: float) -> float:
    return sum(float(r @ np.linalg.solve(c + v * np.eye(c.shape[0]), r)) for r, c in blocks)


def extra_variance(blocks: SeqType[tuple[np.ndarray, np.ndarray]], dof: float,
                   alpha: float) -> float:
    """The extra white variance v of a group of rows, eq. [22]: 0 when their chi-square
    against the noise model passes at `alpha`, else the v >= 0 for which
    sum r^T (C + v I)^-1 r = dof (found by bisection on log v)."""
    if not blocks or dof <= 0:
        return 0.0
    chi2 = _chi2_with(blocks, 0.0)
    if chi2_sf(chi2, dof) >= alpha:
        return 0.0
    hi = max(float(np.max([r @ r for r, _ in blocks])), 1e-300)
    lo = hi * 1e-30
    for _ in range(80):
        mid = np.sqrt(lo * hi)
        if _chi2_with(blocks, mid) > dof:
            lo = mid
        else:
            hi = mid
        if hi / lo < 1.01:
            break
    return float(hi)


def variance_components(sol: Solution, run: RunModel, heading: HeadingModel | None,
                         meas: SeqType[SequenceMeasurement], alpha: float) -> RunModel:
    """The run model with the extra variances of the SRT rows and of the gyro rows set from
    this solution's residuals (eq. [22]); the degrees of freedom are shared out between
    the two groups by their numbers of rows."""
    srt, gyro = _row_blocks(run, heading, meas, sol)
    n_s, n_z = 4 * len(srt), 3 * len(gyro)
    dof = max(sol.dof, 1)
    v_s = extra_variance(srt, dof * n_s / (n_s + n_z), alpha)
    v_z = extra_variance(gyro, dof * n_z / (n_s + n_z), alpha) if gyro else 0.0
    if abs(v_s - run.srt_extra_var) <= 0.05 * max(v_s, run.srt_extra_var, 1e-300) and \
            abs(v_z - run.z_extra_var) <= 0.05 * max(v_z, run.z_extra_var, 1e-300):
        return run
    return replace(run, srt_extra_var=v_s, z_extra_var=v_z)


def model_chi2(sol: Solution, run: RunModel, heading: HeadingModel | None,
               meas: SeqType[SequenceMeasurement]) -> float:
    """chi^2 of a solution against the noise model alone: its residuals weighed without the
    extra variances of eq. [22] (the solution's own chi^2 less what the extra variances
    took away), so that it tests the data against the stated noise."""
    if run.srt_extra_var == 0.0 and run.z_extra_var == 0.0:
        return sol.chi2
    out, r0 = sol.chi2, 0
    for m in meas:
        nm = m.noise
        cov = m.cov + (m.drift_cov if run.drift and run.drift_q > 0 else 0.0)
        rows = 4
        if heading is not None and heading.gyro and m.heading_z is not None:
            rows = 7
            full = np.zeros((7, 7))
            full[:4, :4] = cov
            full[:4, 4:] = nm.cross  # type: ignore[union-attr]
            full[4:, :4] = nm.cross.T  # type: ignore[union-attr]
            full[4:, 4:] = np.diag(nm.var_z)  # type: ignore[union-attr]
            cov = full
        extra = np.diag([run.srt_extra_var] * 4 + [run.z_extra_var] * (rows - 4))
        r = sol.residuals[r0 : r0 + rows]
        out += float(r @ np.linalg.solve(cov, r)) - float(r @ np.linalg.solve(cov + extra, r))
        r0 += rows
    return out

