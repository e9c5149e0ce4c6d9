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
        window; "none" trusts the coefficients.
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
    gyro_bias: Literal["start_window", "none"] = "start_window"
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
        options.measure, options.model_floor_mps2, reuse=reuse, azimuth_rad=azimuth_rad,
    )


def _compensated(data: SequenceData, coefficients: CoefficientSet | None
                 ) -> tuple[np.ndarray, np.ndarray]:
    if coefficients is None:
        return data.dtheta, data.dv
    dt = np.diff(data.t, prepend=data.t[0] - (data.t[1] - data.t[0]))
    return coefficients.apply(data.dtheta, data.dv, dt)


def solve_measurements(
    measurements: SeqType[SequenceMeasurement],
    specs: SeqType[Sequence],
    g: float,
    alpha: float,
    sensitivity: str = "data",
    heading: HeadingModel | None = None,
) -> Solution:
    """Weighted least squares of the residual errors over the given measurements.

    With a heading model, the azimuth errors of the earth-rate frame are solved for too,
    one per start orientation.
    """
    if sensitivity == "data":
        h = np.vstack([m.h for m in measurements])
    else:
        h = np.vstack([sequence_sensitivity(s, g) for s in specs])
    y = np.concatenate([m.vector for m in measurements])
    blocks = [m.cov for m in measurements]
    if heading is None:
        return solve(h, y, blocks, alpha)
    if any(m.noise is None for m in measurements):
        raise ValueError("a measurement has no noise model")
    groups = sorted(set(heading.groups))
    col = np.zeros((4 * len(measurements), len(groups)))  # one azimuth per orientation
    a, z, var = [], [], []
    for i, (m, key) in enumerate(zip(measurements, heading.groups, strict=True)):
        gi = groups.index(key)
        col[4 * i : 4 * i + 4, gi] = m.noise.j_psi  # type: ignore[union-attr]
        if heading.gyro and m.heading_z is not None:  # what the gyro windows say of it
            for r in range(3):
                row = np.zeros(len(groups))
                row[gi] = m.noise.j_z[r]  # type: ignore[union-attr]
                a.append(row)
                z.append(m.heading_z[r])
                var.append(m.noise.var_z[r])  # type: ignore[union-attr]
    rows = (np.array(a), np.array(z), np.array(var)) if a else None
    prior = np.eye(len(groups)) * heading.sigma_rad**2
    return solve(h, y, blocks, alpha, nuisance=col, nuisance_prior=prior, nuisance_rows=rows)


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
    heading = None
    azimuth: dict[str, float] = {}  # azimuth corrections of the earth-rate frame so far
    if options.heading == "orientation" and options.measure.heading_sigma_rad > 0:
        heading = HeadingModel(tuple(orientation_key(s.spec) for s in sequences),
                               options.measure.heading_sigma_rad,
                               gyro=options.gyro_bias != "none")
    pass_options = replace(options, measure=replace(
        options.measure, gyro_bias=options.gyro_bias,
        heading="solver" if heading is not None else "sequence"))
    for it in range(1, options.max_iterations + 1):
        previous = meas
        # Sequences are independent and numpy releases the GIL in its array loops, so
        # they are measured on all cores; results keep the order of `sequences`.
        futures = [
            pool.submit(measure_sequence, s, site, pass_options, coef,
                        previous[i] if previous else None,
                        azimuth.get(heading.groups[i], 0.0) if heading else 0.0)
            for i, s in enumerate(sequences)
        ]
        meas = []
        for s, fut in zip(sequences, futures, strict=True):
            meas.append(fut.result())
            done += 1
            if progress:
                progress(done / total, f"iteration {it}: sequence {s.spec.id}")
        sol = solve_measurements(meas, specs, g, options.alpha, options.sensitivity, heading)
        d_bias = np.mean([m.gyro_bias for m in meas], axis=0)
        if heading is not None:  # the next pass linearises about the azimuths found
            assert sol.nuisance is not None
            for key, d_psi in zip(sorted(set(heading.groups)), sol.nuisance, strict=True):
                azimuth[key] = azimuth.get(key, 0.0) + float(d_psi)
        coef = coef.updated(sol.x, d_bias)
        step = float(np.max(np.abs(sol.x / DISPLAY_SCALE)))
        history.append(step)
        # The passes converge geometrically; from the last two steps, what further passes
        # would still change all together is step * r / (1 - r), r = step / previous.
        if step < options.tolerance:
            converged = True
            break
        if len(history) >= 2 and history[-2] > 0:
            r = step / history[-2]
            if r < 0.5 and step * r / (1.0 - r) < options.tolerance:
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
        gyro_bias_mode=options.gyro_bias,
    )
