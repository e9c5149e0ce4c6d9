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
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from threadpoolctl import threadpool_limits

from station.srt.compensation import CoefficientSet
from station.srt.earth import Site
from station.srt.measurements import MeasureOptions, SequenceMeasurement, measure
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
) -> SequenceMeasurement:
    """Measurements of one sequence (eq. [1]) after compensation with `coefficients`.

    reuse : this sequence's measurement from an earlier pass: its noise model and
        sensitivity are kept and only the measurements are recomputed.
    """
    options = options or ProcessingOptions()
    dt = np.diff(data.t, prepend=data.t[0] - (data.t[1] - data.t[0]))
    if coefficients is not None:
        dtheta, dv = coefficients.apply(data.dtheta, data.dv, dt)
    else:
        dtheta, dv = data.dtheta, data.dv
    return measure(
        data.key, data.spec, data.t, dtheta, dv, data.start_window_s, data.end_window_s, site,
        options.measure, options.model_floor_mps2, reuse=reuse,
    )


def solve_measurements(
    measurements: SeqType[SequenceMeasurement],
    specs: SeqType[Sequence],
    g: float,
    alpha: float,
    sensitivity: str = "data",
) -> Solution:
    """Weighted least squares of the residual errors over the given measurements."""
    if sensitivity == "data":
        h = np.vstack([m.h for m in measurements])
    else:
        h = np.vstack([sequence_sensitivity(s, g) for s in specs])
    y = np.concatenate([m.vector for m in measurements])
    return solve(h, y, [m.cov for m in measurements], alpha)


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
    for it in range(1, options.max_iterations + 1):
        previous = meas
        # Sequences are independent and numpy releases the GIL in its array loops, so
        # they are measured on all cores; results keep the order of `sequences`.
        futures = [
            pool.submit(measure_sequence, s, site, options, coef,
                        previous[i] if previous else None)
            for i, s in enumerate(sequences)
        ]
        meas = []
        for s, fut in zip(sequences, futures, strict=True):
            meas.append(fut.result())
            done += 1
            if progress:
                progress(done / total, f"iteration {it}: sequence {s.spec.id}")
        sol = solve_measurements(meas, specs, g, options.alpha, options.sensitivity)
        mean_bias = np.mean([m.gyro_bias for m in meas], axis=0)
        coef = coef.updated(sol.x, mean_bias)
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
    )
