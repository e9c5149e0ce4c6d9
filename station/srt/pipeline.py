"""The whole SRT computation for one run: measure every sequence, solve, iterate.

SRT-MATH.md sections 4-8: each iteration compensates the stored raw increments with the
current coefficient set, measures every sequence (eq. [1]), solves the linear model
(eqs. [3]-[5]) for the errors that remain, and updates the coefficients (section 8) until
the update is negligible. Arrays in, results out; no I/O.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from collections.abc import Sequence as SeqType
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
from threadpoolctl import threadpool_limits

from station.srt.compensation import CoefficientSet
from station.srt.earth import Site
from station.srt.measurements import (
    MeasureOptions,
    SequenceMeasurement,
    measure,
    start_window_bias,
    window_indices,
)
from station.srt.model import sequence_sensitivity
from station.srt.params import DISPLAY_SCALE, PARAM_NAMES
from station.srt.sequences import Sequence
from station.srt.solver import Solution, solve

ProgressFn = Callable[[float, str], None]


@dataclass(frozen=True)
class SequenceData:
    """The raw data of one sequence as the IMU delivered them.

    t : (N,) s, end of each increment, IMU sample clock.  dtheta : (N, 3) rad.
    dv : (N, 3) m/s.  start_window_s, end_window_s : (t0, t1) s on the same clock; the
    attitude integration starts at start_window_s[0].
    """

    key: str
    spec: Sequence
    t: np.ndarray
    dtheta: np.ndarray
    dv: np.ndarray
    start_window_s: tuple[float, float]
    end_window_s: tuple[float, float]
    rate_dps: float = 0.0


@dataclass(frozen=True)
class ProcessingOptions:
    """Settings of the computation.

    max_iterations : re-processing passes at most (1 = the linear method alone).
    tolerance : stop when the largest update is below this many ppm / urad / ug.
    model_floor_mps2 : floor on every measurement's noise (what the model leaves out).
    alpha : significance level of the residual chi-square check.
    gyro_bias : "start_window" estimates each sequence's gyro bias from its own start
        window; "run" uses one bias for the whole run, the weighted mean of what the start
        windows show, and solves for its residual with the parameters (its noise then
        spreads over all sequences instead of costing each one the full lever arm, which
        halves the sigma of a navigation-grade unit); "auto" (default) takes "run" when the
        start windows agree with one constant bias (chi-square p >= bias_consistency_p)
        and "start_window" when the bias drifts; "none" trusts the coefficients.
    heading : "orientation" solves for one azimuth error of the earth-rate frame per start
        orientation of the fixture (sequences starting at the same angles share the
        fixture heading, mounting and axis angle errors), from all their gyro windows and
        SRT measurements at once; "sequence" estimates it sequence by sequence.
    sensitivity : "data" linearises eqs. [3]-[5] about each sequence's measured motion
        (`measurements.data_sensitivity`); "nominal" uses the seed's model on the nominal
        Table 1 geometry (`model.sequence_sensitivity`), the plain linear method.
    """

    measure: MeasureOptions = field(default_factory=MeasureOptions)
    max_iterations: int = 6
    tolerance: float = 0.01
    model_floor_mps2: float = 2e-7
    alpha: float = 1e-3
    sensitivity: Literal["data", "nominal"] = "data"
    gyro_bias: Literal["auto", "start_window", "run", "none"] = "auto"
    bias_consistency_p: float = 0.01
    heading: Literal["orientation", "sequence"] = "orientation"


@dataclass(frozen=True)
class ProcessResult:
    """Outcome of processing one run.

    errors / sigma : {name: value} of the 24 parameters, SI, errors of the raw data.
    coefficients : the compensation that removes them (with the mean gyro bias).
    """

    errors: dict[str, float]
    sigma: dict[str, float | None]
    gyro_bias_radps: dict[str, float]
    iterations: int
    converged: bool
    residual_rms_mps2: float
    chi2: float
    dof: int
    p_value: float
    consistent: bool
    fixed: tuple[str, ...]
    measurements: tuple[SequenceMeasurement, ...]
    residuals: dict[str, list[float]]
    coefficients: CoefficientSet
    update_history: tuple[float, ...]
    gyro_bias_mode: str = "start_window"
    bias_survey_p: float | None = None

    def as_dict(self) -> dict[str, Any]:
        """The INTERFACES.md section 2 object (plus extra fields)."""
        return {
            "errors": self.errors,
            "sigma": self.sigma,
            "gyro_bias_radps": self.gyro_bias_radps,
            "iterations": self.iterations,
            "converged": self.converged,
            "residual_rms_mps2": self.residual_rms_mps2,
            "chi2": self.chi2,
            "dof": self.dof,
            "p_value": self.p_value,
            "consistent": self.consistent,
            "unobservable": list(self.fixed),
            "gyro_bias_mode": self.gyro_bias_mode,
            "gyro_bias_consistency_p": self.bias_survey_p,
            "sequences": [
                {**m.as_dict(), "residual_mps2": self.residuals[m.key]} for m in self.measurements
            ],
            "coefficients": self.coefficients.as_dict(),
        }


def measure_sequence(
    data: SequenceData,
    site: Site,
    options: ProcessingOptions | None = None,
    coefficients: CoefficientSet | None = None,
    reuse: SequenceMeasurement | None = None,
    given_bias: np.ndarray | None = None,
    azimuth_rad: float = 0.0,
) -> SequenceMeasurement:
    """Measurements of one sequence (eq. [1]) after compensation with `coefficients`.

    reuse : this sequence's measurement from an earlier pass: its noise model and
        sensitivity are kept and only the measurements are recomputed.
    """
    options = options or ProcessingOptions()
    dtheta, dv = _compensated(data, coefficients)
    return measure(
        data.key, data.spec, data.t, dtheta, dv, data.start_window_s, data.end_window_s, site,
        options.measure, options.model_floor_mps2, reuse=reuse, given_bias=given_bias,
        azimuth_rad=azimuth_rad,
    )


def _compensated(data: SequenceData, coefficients: CoefficientSet | None
                 ) -> tuple[np.ndarray, np.ndarray]:
    if coefficients is None:
        return data.dtheta, data.dv
    dt = np.diff(data.t, prepend=data.t[0] - (data.t[1] - data.t[0]))
    return coefficients.apply(data.dtheta, data.dv, dt)


@dataclass(frozen=True)
class BiasSurvey:
    """One gyro bias for the run from the start windows (compensated frame).

    bias : (3,) rad/s weighted mean.  cov : (3, 3) its covariance.  drift_var : (3,)
    (rad/s)^2, scatter beyond the noise (a bias that wanders between sequences).
    chi2, dof, p_value : agreement of the start windows with one constant bias.
    """

    bias: np.ndarray
    cov: np.ndarray
    drift_var: np.ndarray
    chi2: float
    dof: int
    p_value: float


def _start_bias(s: SequenceData, site: Site, options: ProcessingOptions,
                coefficients: CoefficientSet | None) -> tuple[np.ndarray, np.ndarray]:
    # Only the start window is needed: compensate just that stretch of the data.
    idx = window_indices(s.t, s.start_window_s, f"sequence {s.key}: start")
    lo, hi = max(int(idx[0]) - 1, 0), int(idx[-1]) + 1
    part = replace(s, t=s.t[lo:hi], dtheta=s.dtheta[lo:hi], dv=s.dv[lo:hi])
    dtheta, dv = _compensated(part, coefficients)
    return start_window_bias(s.key, s.spec, part.t, dtheta, dv, s.start_window_s, site,
                             options.measure)


def survey_gyro_bias(
    sequences: SeqType[SequenceData], site: Site, options: ProcessingOptions,
    coefficients: CoefficientSet | None, pool: ThreadPoolExecutor | None = None,
) -> BiasSurvey:
    """Whether the start windows agree with one constant gyro bias, and its value."""
    from scipy.special import gammaincc

    if pool is None:
        found = [_start_bias(s, site, options, coefficients) for s in sequences]
    else:
        found = list(pool.map(lambda s: _start_bias(s, site, options, coefficients),
                              sequences))
    b = np.array([f[0] for f in found])
    v = np.maximum(np.array([f[1] for f in found]), 1e-40)
    wsum = np.sum(1.0 / v, axis=0)
    mean = np.sum(b / v, axis=0) / wsum
    chi2 = float(np.sum((b - mean) ** 2 / v))
    n = len(sequences)
    dof = 3 * (n - 1)
    p = float(gammaincc(dof / 2.0, chi2 / 2.0)) if dof > 0 else 1.0
    ratio = chi2 / dof if dof > 0 else 1.0
    drift = np.maximum(0.0, ratio - 1.0) * np.mean(v, axis=0)
    cov = np.diag(1.0 / wsum + drift / n)
    return BiasSurvey(mean, cov, drift, chi2, dof, p)


def solve_measurements(
    measurements: SeqType[SequenceMeasurement],
    specs: SeqType[Sequence],
    g: float,
    alpha: float,
    sensitivity: str = "data",
    survey: BiasSurvey | None = None,
    heading: HeadingModel | None = None,
) -> Solution:
    """Weighted least squares of the residual errors over the given measurements.

    With a bias survey (one gyro bias for the run), the residual of that bias is solved
    for too, under the survey's covariance, and any drift the start windows showed
    widens each sequence's noise. With a heading model, the azimuth errors of the
    earth-rate frame are solved for too, one per start orientation.
    """
    if sensitivity == "data":
        h = np.vstack([m.h for m in measurements])
    else:
        h = np.vstack([sequence_sensitivity(s, g) for s in specs])
    y = np.concatenate([m.vector for m in measurements])
    blocks = [m.cov for m in measurements]
    if survey is None and heading is None:
        return solve(h, y, blocks, alpha)
    if any(m.noise is None for m in measurements):
        raise ValueError("a measurement has no noise model")
    n = len(measurements)
    cols: list[np.ndarray] = []  # nuisance columns, (4 n, q_i) each
    priors: list[np.ndarray] = []
    if survey is not None:
        j_b = [m.noise.j_bias for m in measurements]  # type: ignore[union-attr]
        blocks = [b + jb @ np.diag(survey.drift_var) @ jb.T
                  for b, jb in zip(blocks, j_b, strict=True)]
        cols.append(np.vstack(j_b))
        priors.append(survey.cov)
    rows = None
    if heading is not None:
        groups = sorted(set(heading.groups))
        col = np.zeros((4 * n, len(groups)))
        a, z, var = [], [], []
        for i, (m, key) in enumerate(zip(measurements, heading.groups, strict=True)):
            gi = groups.index(key)
            col[4 * i : 4 * i + 4, gi] = m.noise.j_psi  # type: ignore[union-attr]
            if heading.gyro and m.heading_z is not None:
                for r in range(3):
                    row = np.zeros(len(groups))
                    row[gi] = m.noise.j_z[r]  # type: ignore[union-attr]
                    a.append(row)
                    z.append(m.heading_z[r])
                    var.append(m.noise.var_z[r])  # type: ignore[union-attr]
        cols.append(col)
        priors.append(np.eye(len(groups)) * heading.sigma_rad**2)
        q_before = sum(c.shape[1] for c in cols[:-1])
        if a:
            a_full = np.zeros((len(a), q_before + len(groups)))
            a_full[:, q_before:] = np.array(a)
            rows = (a_full, np.array(z), np.array(var))
    q = sum(c.shape[1] for c in cols)
    prior = np.zeros((q, q))
    i = 0
    for p in priors:
        prior[i : i + p.shape[0], i : i + p.shape[0]] = p
        i += p.shape[0]
    return solve(h, y, blocks, alpha, nuisance=np.hstack(cols), nuisance_prior=prior,
                 nuisance_rows=rows)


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


def process(
    sequences: SeqType[SequenceData],
    site: Site,
    options: ProcessingOptions | None = None,
    coefficients: CoefficientSet | None = None,
    progress: ProgressFn | None = None,
) -> ProcessResult:
    """Calibrate from the raw data of a run: iterate measure -> solve -> update.

    coefficients : the compensation the data are processed with at first (nominal when
        None); the returned errors are always those of the raw data.
    progress : called as progress(fraction done, note) between sequences.
    """
    # The per-sample products are (N, 3) x (3, 3): BLAS threads only slow them down.
    workers = max(1, min(len(sequences), os.cpu_count() or 1))
    with threadpool_limits(limits=1, user_api="blas"), ThreadPoolExecutor(workers) as pool:
        return _process(sequences, site, options, coefficients, progress, pool)


def _process(
    sequences: SeqType[SequenceData],
    site: Site,
    options: ProcessingOptions | None,
    coefficients: CoefficientSet | None,
    progress: ProgressFn | None,
    pool: ThreadPoolExecutor,
) -> ProcessResult:
    options = options or ProcessingOptions()
    if not sequences:
        raise ValueError("no sequences to process")
    keys = [s.key for s in sequences]
    if len(set(keys)) != len(keys):
        raise ValueError("sequence keys must be unique")
    coef = coefficients or CoefficientSet.nominal()
    g = site.g
    specs = [s.spec for s in sequences]
    history: list[float] = []
    total = options.max_iterations * len(sequences)
    done = 0
    converged = False
    sol: Solution | None = None
    meas: list[SequenceMeasurement] = []
    mode: str | None = None  # gyro-bias handling, decided in the first pass and kept
    survey: BiasSurvey | None = None
    heading = None
    azimuth: dict[str, float] = {}  # azimuth corrections of the earth-rate frame so far
    if options.heading == "orientation" and options.measure.heading_sigma_rad > 0:
        heading = HeadingModel(tuple(orientation_key(s.spec) for s in sequences),
                               options.measure.heading_sigma_rad,
                               gyro=options.gyro_bias != "none")
    for it in range(1, options.max_iterations + 1):
        given = None
        if options.gyro_bias in ("auto", "run"):
            survey = survey_gyro_bias(sequences, site, options, coef, pool)
            if mode is None:
                agree = survey.p_value >= options.bias_consistency_p
                mode = "run" if options.gyro_bias == "run" or agree else "start_window"
            given = survey.bias if mode == "run" else None
        elif mode is None:
            mode = options.gyro_bias
        pass_options = replace(options, measure=replace(
            options.measure, gyro_bias="given" if mode == "run" else mode,
            heading="solver" if heading is not None else "sequence"))
        previous = meas
        # Sequences are independent and numpy releases the GIL in its array loops, so
        # they are measured on all cores; results keep the order of `sequences`.
        futures = [
            pool.submit(measure_sequence, s, site, pass_options, coef,
                        previous[i] if previous else None, given,
                        azimuth.get(heading.groups[i], 0.0) if heading else 0.0)
            for i, s in enumerate(sequences)
        ]
        meas = []
        for s, fut in zip(sequences, futures, strict=True):
            meas.append(fut.result())
            done += 1
            if progress:
                progress(done / total, f"iteration {it}: sequence {s.spec.id}")
        run_survey = survey if mode == "run" else None
        sol = solve_measurements(meas, specs, g, options.alpha, options.sensitivity,
                                 run_survey, heading)
        if run_survey is not None:
            assert sol.nuisance is not None
            d_bias = run_survey.bias + sol.nuisance[:3]
        else:
            d_bias = np.mean([m.gyro_bias for m in meas], axis=0)
        if heading is not None:  # the next pass linearises about the azimuths found
            assert sol.nuisance is not None
            found = sol.nuisance[3 if run_survey is not None else 0 :]
            for key, d_psi in zip(sorted(set(heading.groups)), found, strict=True):
                azimuth[key] = azimuth.get(key, 0.0) + float(d_psi)
        coef = coef.updated(sol.x, d_bias)
        step = float(np.max(np.abs(sol.x / DISPLAY_SCALE)))
        history.append(step)
        # The model is linear to first order, so what another pass would still change is
        # of the order of the square of this step: below the tolerance, stop here.
        if step < options.tolerance or (step * 1e-6) ** 2 / 1e-6 < 0.1 * options.tolerance:
            converged = True
            break
    assert sol is not None
    if progress:
        progress(1.0, "done")
    sigma = {
        n: (None if n in sol.fixed else float(s))
        for n, s in zip(PARAM_NAMES, sol.sigma, strict=True)
    }
    bias = coef.gyro_bias
    residuals = {}
    for i, m in enumerate(meas):
        residuals[m.key] = [float(v) for v in sol.residuals[4 * i : 4 * i + 4]]
    return ProcessResult(
        errors=coef.errors(),
        sigma=sigma,
        gyro_bias_radps={"bx": float(bias[0]), "by": float(bias[1]), "bz": float(bias[2])},
        iterations=len(history),
        converged=converged,
        residual_rms_mps2=sol.residual_rms,
        chi2=sol.chi2,
        dof=sol.dof,
        p_value=sol.p_value,
        consistent=sol.consistent,
        fixed=sol.fixed,
        measurements=tuple(meas),
        residuals=residuals,
        coefficients=coef,
        update_history=tuple(history),
        gyro_bias_mode=mode or options.gyro_bias,
        bias_survey_p=survey.p_value if survey is not None else None,
    )
