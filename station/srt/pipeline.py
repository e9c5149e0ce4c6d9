"""The whole SRT computation for one run: measure every sequence, solve, iterate.

docs/srt-math.md sections 4-8: each iteration compensates the stored raw increments with the
current coefficient set, measures every sequence (eq. [1]), solves the linear model
(eqs. [3]-[5]) for the errors that remain, and updates the coefficients (section 8) until
the update is negligible. Arrays in, results out; no I/O.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from collections.abc import Sequence as SeqType
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
from threadpoolctl import threadpool_limits

from station.srt.chisquare import chi2_sf
from station.srt.compensation import CoefficientSet
from station.srt.drift import drift_intensity
from station.srt.earth import EARTH_RATE, Site
from station.srt.gyro_bias import SequenceTiming
from station.srt.measurements import (
    GyroBiasMode,
    HeadingMode,
    MeasureOptions,
    NoiseInput,
    SequenceMeasurement,
    SoFar,
    earth_rate_bstrt,
    measure,
    window_indices,
)
from station.srt.noise import NoiseFigures, noise_figures
from station.srt.observability import (
    OBSERVABILITY_TOL,
    Observability,
    held_prior_sigma,
    structural,
)
from station.srt.params import ALL_NAMES, DEG_H_G, GROUP_OF, names_for
from station.srt.sequences import Sequence
from station.srt.solver import Solution
from station.srt.system import (
    HeadingModel,
    RunModel,
    drift_from_gyro_rows,
    model_chi2,
    next_linearisation,
    orientation_key,
    solve_measurements,
    variance_components,
)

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
    tolerance : stop when the largest update is below this many ppm / urad / ug (deg/h/g).
    model_floor_mps2 : floor on every measurement's noise (what the model leaves out).
    alpha : significance level of the residual chi-square check.
    gyro_bias, heading : `measure.gyro_bias` and `measure.heading` (`MeasureOptions`), read
        here because the run's model follows them too.
    sensitivity : "data" linearises eqs. [3]-[5] about each sequence's measured motion
        (`linearisation.data_sensitivity`); "nominal" uses the seed's model on the nominal
        Table 1 geometry (`model.sequence_sensitivity`), the plain linear method.
    g_sensitivity : also estimate the 9 gyro g-sensitivities (eq. [15]).
    held_prior_sigma : prior one-sigma (SI) of parameters the sequences cannot separate,
        by name; missing names take `observability.DEFAULT_HELD_PRIOR_DISPLAY` [21].
    birge : scale the sigmas by the Birge ratio when the chi-square check fails [22].
    observability_tol : relative singular-value tolerance of the structural decision.
    """

    measure: MeasureOptions = field(default_factory=MeasureOptions)
    max_iterations: int = 6
    tolerance: float = 0.01
    model_floor_mps2: float = 2e-7
    alpha: float = 1e-3
    sensitivity: Literal["data", "nominal"] = "data"
    g_sensitivity: bool = False
    held_prior_sigma: Mapping[str, float] | None = None
    birge: bool = True
    observability_tol: float = OBSERVABILITY_TOL

    def __post_init__(self) -> None:
        if self.max_iterations < 1:
            raise ValueError("max_iterations must be at least 1")
        if self.g_sensitivity and self.sensitivity == "nominal":
            raise ValueError("the g-sensitivities need the data sensitivity (the nominal "
                             "model has no time line)")
        if self.held_prior_sigma:
            unknown = sorted(set(self.held_prior_sigma) - set(ALL_NAMES))
            if unknown:
                raise ValueError(f"unknown parameter(s) in held_prior_sigma: "
                                 f"{', '.join(unknown)}")

    @property
    def gyro_bias(self) -> GyroBiasMode:
        return self.measure.gyro_bias

    @property
    def heading(self) -> HeadingMode:
        return self.measure.heading


@dataclass(frozen=True)
class ProcessResult:
    """Outcome of processing one run.

    errors / sigma : {name: value} of the 24 parameters (33 with the g-sensitivities), SI,
        errors of the raw data; sigma None for a parameter held at the input coefficients
        (named in `fixed`, reported as `unobservable`).
    coefficients : the compensation that removes them (with the mean gyro bias).
    stop_reason : why the iteration stopped, in words.
    chi2, dof, p_value, consistent : the chi-square test of the fit against the stated
        noise model (white noise of the windows and the drift model).
    birge_ratio : sqrt(chi2 / dof).
    sigma_scale : by how much the sigmas grew beyond what the noise model alone gives
        (geometric mean over the estimated parameters; 1 when the fit is consistent).
    sigma_noise_model : the sigmas from the noise model alone, before that widening.
    warnings : what the data show that the chosen model leaves out, in words.
    observability : the structural decision (held parameters, confounded combinations).
    noise : the unit's noise figures from the stationary windows (None if not computed).
    gyro_drift_q : random-walk intensity of the gyro bias found in the run, rad^2/s^3.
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
    stop_reason: str = ""
    sigma_scale: float = 1.0
    birge_ratio: float = 1.0
    observability: Observability | None = None
    noise: NoiseFigures | None = None
    gyro_drift_q: float = 0.0
    g_sensitivity: bool = False
    held_prior_sigma: dict[str, float] = field(default_factory=dict)
    sigma_noise_model: dict[str, float | None] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()

    def as_dict(self) -> dict[str, Any]:
        """The docs/formats.md `process --json` object (plus extra fields)."""
        confounded = ([c.as_dict() for c in self.observability.confounded]
                      if self.observability is not None else [])
        return {
            "errors": self.errors,
            "sigma": self.sigma,
            "gyro_bias_radps": self.gyro_bias_radps,
            "iterations": self.iterations,
            "converged": self.converged,
            "stop_reason": self.stop_reason,
            "residual_rms_mps2": self.residual_rms_mps2,
            "chi2": self.chi2,
            "dof": self.dof,
            "p_value": self.p_value,
            "consistent": self.consistent,
            "birge_ratio": self.birge_ratio,
            "sigma_scale": self.sigma_scale,
            "sigma_noise_model": self.sigma_noise_model,
            "warnings": list(self.warnings),
            "unobservable": list(self.fixed),
            "confounded": confounded,
            "held_prior_sigma": self.held_prior_sigma,
            "observability": (self.observability.as_dict()
                              if self.observability is not None else None),
            "g_sensitivity": self.g_sensitivity,
            "gyro_bias_mode": self.gyro_bias_mode,
            "gyro_drift": {
                "intensity_rad2ps3": self.gyro_drift_q,
                "rate_random_walk_deg_h_rt_h": float(np.sqrt(self.gyro_drift_q)
                                                     * 180.0 / np.pi * 3600.0 * 60.0),
            },
            "noise": self.noise.as_dict() if self.noise is not None else None,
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
    bias_change: np.ndarray | None = None,
    drift_q: float = 0.0,
) -> SequenceMeasurement:
    """Measurements of one sequence (eq. [1]) after compensation with `coefficients`.

    reuse : this sequence's measurement from an earlier pass: its noise model and
        sensitivity are kept and only the measurements are recomputed.
    bias_change : (3,) rad/s, the gyro-bias change over the sequence found so far, and
        drift_q the gyro bias's random-walk intensity, rad^2/s^3 [18].
    """
    options = options or ProcessingOptions()
    dtheta, dv = _compensated(data, coefficients)
    return measure(
        data.key, data.spec, data.t, dtheta, dv, data.start_window_s, data.end_window_s, site,
        replace(options.measure, g_sensitivity=options.g_sensitivity),
        NoiseInput(options.model_floor_mps2), SoFar(reuse, azimuth_rad, bias_change, drift_q),
    )


def _compensated(data: SequenceData, coefficients: CoefficientSet | None
                 ) -> tuple[np.ndarray, np.ndarray]:
    if coefficients is None:
        return data.dtheta, data.dv
    dt = np.diff(data.t, prepend=data.t[0] - (data.t[1] - data.t[0]))
    return coefficients.apply(data.dtheta, data.dv, dt)


#: Largest update (ppm, urad, ug) after which a pass may keep the previous pass's noise
#: model and sensitivities: after a larger one they are evaluated again about the new
#: coefficients (the signs the asymmetry sees and the levelling depend on them).
RELINEARISE_ABOVE = 3000.0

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
    options = options or ProcessingOptions()
    if not sequences:
        raise ValueError("no sequences to process")
    keys = [s.key for s in sequences]
    if len(set(keys)) != len(keys):
        raise ValueError("sequence keys must be unique")
    # The per-sample products are (N, 3) x (3, 3): BLAS threads only slow them down.
    workers = max(1, min(len(sequences), os.cpu_count() or 1))
    with threadpool_limits(limits=1, user_api="blas"), ThreadPoolExecutor(workers) as pool:
        run = _Run.of(sequences, site, options, pool, progress)
        start = _start(run, coefficients or CoefficientSet.nominal())
        passes = _iterate(run, start)
        return _result(run, start, passes)


@dataclass(frozen=True)
class _Run:
    """What every pass over one run's sequences works with, fixed before the first."""

    sequences: SeqType[SequenceData]
    site: Site
    options: ProcessingOptions
    specs: list[Sequence]
    names: tuple[str, ...]
    scale: np.ndarray  # display scale of each parameter: updates in ppm, urad, ug
    heading: HeadingModel | None
    pool: ThreadPoolExecutor
    progress: ProgressFn | None

    @classmethod
    def of(cls, sequences: SeqType[SequenceData], site: Site, options: ProcessingOptions,
           pool: ThreadPoolExecutor, progress: ProgressFn | None) -> _Run:
        names = names_for(options.g_sensitivity)
        heading = None
        if options.heading == "orientation" and options.measure.heading_sigma_rad > 0:
            heading = HeadingModel(tuple(orientation_key(s.spec) for s in sequences),
                                   options.measure.heading_sigma_rad,
                                   gyro=options.gyro_bias != "none")
        return cls(sequences, site, options, [s.spec for s in sequences], names,
                   np.array([GROUP_OF[n].display_scale for n in names]), heading, pool,
                   progress)

    def solve(self, meas: SeqType[SequenceMeasurement], model: RunModel) -> Solution:
        """The linear solution of one pass's measurements under `model` (eqs. [3]-[5])."""
        return solve_measurements(meas, self.specs, self.site.g, self.options.alpha,
                                  self.options.sensitivity, self.heading, model)


@dataclass(frozen=True)
class _Start:
    """Where the passes start: the coefficients (with the run's mean gyro bias), the run
    model of the first pass, the structural observability and the noise figures (these
    two worked out on the pool while the windows are first looked at)."""

    coef: CoefficientSet
    model: RunModel
    obs: Observability
    prior_sigma: np.ndarray
    noise: Future[NoiseFigures | None]


def _start(run: _Run, coef: CoefficientSet) -> _Start:
    options, sequences, pool = run.options, run.sequences, run.pool
    # What the sequences can determine, decided once on the nominal design [21], and the
    # noise figures of the raw stationary windows: neither depends on the passes, so both
    # are worked out on the pool while the windows are first looked at.
    obs_job = pool.submit(structural, run.specs, run.site.g, options.g_sensitivity,
                          [sequence_timing(s) for s in sequences], options.observability_tol)
    windows = list(pool.map(_window_indices, sequences))
    noise_job = pool.submit(_noise_figures, sequences, windows)
    drift = options.gyro_bias == "drift"
    q0 = 0.0
    if options.gyro_bias != "none":
        # Start from the run's mean gyro bias, so that the first pass already sees the
        # signs of the rates the later passes see (the asymmetry acts on them).
        first = _first_look(sequences, windows, run.site, options, coef, pool)
        coef = coef.updated(np.zeros(len(run.names)), first.start_bias.mean(axis=0))
        # The first pass takes the drift the windows show on the nominal geometry, so that
        # a drift the data have is not forced into the azimuths; later passes the run's
        # own intensity after the fit [20].
        if drift:
            q0 = first.first_drift(options.measure.heading_sigma_rad, EARTH_RATE)
    obs = obs_job.result()
    prior_sigma = held_prior_sigma(options.held_prior_sigma, run.names)
    model = RunModel(run.names, tuple(obs.free_index), prior_sigma**2, options.birge, drift,
                     q0, {}, tuple(np.zeros(3) for _ in sequences))
    return _Start(coef, model, obs, prior_sigma, noise_job)


@dataclass(frozen=True)
class _Passes:
    """How the passes ended: the coefficients after the last applied update, the last
    pass's measurements, solution and run model, the drift intensity that pass used, the
    updates applied (ppm, urad, ug) and why the iteration stopped."""

    coef: CoefficientSet
    meas: list[SequenceMeasurement]
    sol: Solution
    model: RunModel
    q_used: float
    history: tuple[float, ...]
    converged: bool
    stop_reason: str


def _iterate(run: _Run, start: _Start) -> _Passes:
    """Measure, solve and update until the update is negligible (section 8), the pass
    limit is reached, or an update would diverge (then it is not applied)."""
    options = run.options
    coef, model, q_used = start.coef, start.model, start.model.drift_q
    history: list[float] = []
    meas: list[SequenceMeasurement] = []
    sol: Solution | None = None
    unsettled = converged = False
    stop_reason = ""
    for it in range(1, options.max_iterations + 1):
        reuse = meas if meas and history[-1] < RELINEARISE_ABOVE else None
        meas = _measure_pass(run, coef, model, reuse, it)
        sol, model = _fit(run, meas, model)
        step = float(np.max(np.abs(sol.x / run.scale)))
        stop_reason = _diverging(step, history, it, options.tolerance)
        if stop_reason:
            break
        new_coef = coef.updated(sol.x, np.mean([m.gyro_bias for m in meas], axis=0))
        problem = _implausible(new_coef)
        if problem:
            stop_reason = f"diverging: pass {it} would make {problem}; stopped before applying it"
            break
        coef = new_coef
        history.append(step)
        q_used = model.drift_q
        settled = True
        if model.drift:  # the drift intensity of the next pass: what a drift-free fit leaves
            q_next = drift_from_gyro_rows(
                run.solve(meas, replace(model, drift_q=0.0, srt_extra_var=0.0,
                                        z_extra_var=0.0)), model, run.heading, meas)
            settled = _same_intensity(q_used, q_next, max(m.noise.span_s for m in meas))  # type: ignore[union-attr]
            model = replace(model, drift_q=q_next)
        model = next_linearisation(model, sol, run.heading)
        unsettled = not settled
        if unsettled:  # the weights change: another pass, whatever the update
            continue
        stop_reason = _converged(history, options.tolerance)
        if stop_reason:
            converged = True
            break
    assert sol is not None
    if not stop_reason:
        stop_reason = _not_converged(history, unsettled, options)
    return _Passes(coef, meas, sol, model, q_used, tuple(history), converged, stop_reason)


def _measure_pass(run: _Run, coef: CoefficientSet, model: RunModel,
                  reuse: SeqType[SequenceMeasurement] | None, it: int
                  ) -> list[SequenceMeasurement]:
    """Every sequence measured after `coef` (eq. [1]), keeping the noise model and
    sensitivity of `reuse` when given. Sequences are independent and numpy releases the
    GIL in its array loops, so they are measured on all cores; results keep the order of
    `sequences`."""
    heading = run.heading
    futures = [
        run.pool.submit(measure_sequence, s, run.site, run.options, coef,
                        reuse[i] if reuse else None,
                        model.azimuth.get(heading.groups[i], 0.0) if heading else 0.0,
                        model.bias_change[i], model.drift_q)
        for i, s in enumerate(run.sequences)
    ]
    meas = []
    n, total = len(run.sequences), run.options.max_iterations * len(run.sequences)
    for k, (s, fut) in enumerate(zip(run.sequences, futures, strict=True)):
        meas.append(fut.result())
        if run.progress:
            run.progress(((it - 1) * n + k + 1) / total, f"iteration {it}: sequence {s.spec.id}")
    return meas


def _fit(run: _Run, meas: SeqType[SequenceMeasurement], model: RunModel
         ) -> tuple[Solution, RunModel]:
    """The pass's solution; with Birge scaling, re-solved with the extra variance the
    scatter beyond the noise model shows [22] (at most twice)."""
    sol = run.solve(meas, model)
    if run.options.birge:
        for _ in range(2):
            comp = variance_components(sol, model, run.heading, meas, run.options.alpha)
            if comp == model:
                break
            model = comp
            sol = run.solve(meas, model)
    return sol, model


def _diverging(step: float, history: SeqType[float], it: int, tolerance: float) -> str:
    """Why the update of pass `it` (largest component `step`, ppm, urad, ug) must not be
    applied, in words; empty when it may be."""
    if not np.isfinite(step):
        return f"pass {it} gave a non-finite update: stopped before applying it"
    if len(history) >= 2 and step > 1.5 * history[-1] and step > 10 * tolerance:
        return (f"diverging: the update grew from {history[-1]:.3g} to {step:.3g} (ppm, "
                f"urad, ug) at pass {it}; stopped before applying it")
    return ""


def _converged(history: SeqType[float], tolerance: float) -> str:
    """Why the passes have converged after the updates `history`, in words; empty when
    they have not. The passes converge geometrically; from the last two steps, what
    further passes would still change all together is step * r / (1 - r),
    r = step / previous."""
    step = history[-1]
    if step < tolerance:
        return (f"converged: the last update, {step:.3g}, is below the tolerance "
                f"{tolerance:g} (ppm, urad, ug)")
    if len(history) >= 2 and history[-2] > 0:
        r = step / history[-2]
        if r < 0.5 and step * r / (1.0 - r) < tolerance:
            return (f"converged: the updates shrink by {r:.2g} per pass, so further passes "
                    f"would change less than {tolerance:g}")
    return ""


def _not_converged(history: SeqType[float], unsettled: bool,
                   options: ProcessingOptions) -> str:
    """Why the pass limit ended the iteration, in words."""
    if unsettled and history[-1] < options.tolerance:
        return (f"not converged: after {options.max_iterations} pass(es) the gyro drift "
                f"intensity still changes (last update {history[-1]:.3g} ppm, urad, ug): "
                "allow more iterations")
    return (f"not converged: {options.max_iterations} pass(es), the last update "
            f"{history[-1]:.3g} is above the tolerance {options.tolerance:g} "
            "(ppm, urad, ug): allow more iterations")


def _result(run: _Run, start: _Start, passes: _Passes) -> ProcessResult:
    """The result of the last pass: sigmas with and without the widening beyond the noise
    model, the chi-square test, residuals, noise figures and warnings."""
    options, names, heading = run.options, run.names, run.heading
    sol, model, meas, coef = passes.sol, passes.model, passes.meas, passes.coef
    if run.progress:
        run.progress(1.0, "done")
    sigma = {
        n: (None if n in sol.fixed else float(s))
        for n, s in zip(names, sol.sigma, strict=True)
    }
    # The test of the data against the stated noise model, and by how much the sigmas grew
    # beyond what that model alone gives (extra variance and Birge scaling, eq. [22]).
    chi2 = model_chi2(sol, model, heading, meas)
    p_value = chi2_sf(chi2, sol.dof) if sol.dof > 0 else 1.0
    plain = sol
    if model.srt_extra_var or model.z_extra_var or sol.sigma_scale != 1.0:
        plain = run.solve(meas, replace(model, srt_extra_var=0.0, z_extra_var=0.0,
                                        birge=False))
    sigma_model = {n: (None if n in plain.fixed else float(v))
                   for n, v in zip(names, plain.sigma, strict=True)}
    ratios = [sigma[n] / sigma_model[n] for n in names
              if sigma[n] is not None and sigma_model[n]]  # type: ignore[operator]
    sigma_scale = float(np.exp(np.mean(np.log(ratios)))) if ratios else 1.0
    bias = coef.gyro_bias
    residuals, srt_rows, r0 = {}, [], 0
    for m in meas:
        residuals[m.key] = [float(v) for v in sol.residuals[r0 : r0 + 4]]
        srt_rows.extend(residuals[m.key])
        r0 += 4 + (3 if heading is not None and heading.gyro and m.heading_z is not None else 0)
    warnings = []
    if not options.g_sensitivity and heading is not None and heading.gyro:
        hint = _g_sensitivity_evidence(meas, model.drift_q, options.alpha)
        if hint:
            warnings.append(hint)
    return ProcessResult(
        errors=coef.errors(options.g_sensitivity),
        sigma=sigma,
        gyro_bias_radps={"bx": float(bias[0]), "by": float(bias[1]), "bz": float(bias[2])},
        iterations=len(passes.history),
        converged=passes.converged,
        residual_rms_mps2=float(np.sqrt(np.mean(np.square(srt_rows)))),
        chi2=chi2,
        dof=sol.dof,
        p_value=p_value,
        consistent=p_value >= options.alpha,
        fixed=sol.fixed,
        measurements=tuple(meas),
        residuals=residuals,
        coefficients=coef,
        update_history=passes.history,
        gyro_bias_mode=options.gyro_bias,
        stop_reason=passes.stop_reason,
        sigma_scale=sigma_scale,
        birge_ratio=float(np.sqrt(chi2 / sol.dof)) if sol.dof > 0 else 1.0,
        sigma_noise_model=sigma_model,
        warnings=tuple(warnings),
        observability=start.obs,
        noise=start.noise.result(),
        gyro_drift_q=passes.q_used,
        g_sensitivity=options.g_sensitivity,
        held_prior_sigma={n: float(start.prior_sigma[names.index(n)]) for n in sol.fixed},
    )


#: Smallest g-sensitivity worth a warning when it is not estimated, deg/h/g (a
#: navigation-grade gyro's is about 0.005).
G_SENSITIVITY_NOTICE_DEG_H_G = 0.01

#: A bias change over a sequence below this is no drift for any grade (navigation-grade
#: bias instability is 0.0035 deg/h): 0.001 deg/h, rad/s.
DRIFT_NEGLIGIBLE_RADPS = 5e-9


def _g_sensitivity_evidence(meas: SeqType[SequenceMeasurement], drift_q: float,
                            alpha: float) -> str:
    """A warning when the gyro rows show a g-sensitivity the processing does not estimate:
    the end-minus-start window rates regressed on the change of specific force (eq. [17]),
    G = argmin sum_i |z_i - G df_i|^2 / var_i, tested against zero at `alpha`, and at
    least G_SENSITIVITY_NOTICE_DEG_H_G in size."""
    rows, ys = [], []
    for m in meas:
        nm = m.noise
        if nm is None or m.heading_z is None:
            continue
        var = nm.var_z + drift_q * nm.span_s
        rows.append(np.kron(np.eye(3), nm.df[None, :]) / np.sqrt(var)[:, None])
        ys.append((m.heading_z + m.bias_change) / np.sqrt(var))
    if not rows:
        return ""
    a, y = np.vstack(rows), np.concatenate(ys)
    if np.linalg.matrix_rank(a) < 9:
        return ""
    g_hat, *_ = np.linalg.lstsq(a, y, rcond=None)
    info = a.T @ a
    chi2 = float(g_hat @ info @ g_hat)
    if chi2_sf(chi2, 9) >= alpha:
        return ""
    worst = float(np.max(np.abs(g_hat))) / DEG_H_G
    if worst < G_SENSITIVITY_NOTICE_DEG_H_G:
        return ""
    return (f"the gyro rows show a g-sensitivity the model lacks (up to {worst:.3g} deg/h/g, "
            f"chi2 {chi2:.3g} on 9): process with the g-sensitivity group "
            "(--g-sensitivity, [processing] g_sensitivity = true)")


def _same_intensity(q: float, q_next: float, span_s: float) -> bool:
    """Whether two drift intensities weigh the data alike: within 20 %, or both too small
    to matter (a bias change over the longest sequence below DRIFT_NEGLIGIBLE_RADPS)."""
    if max(q, q_next) * span_s <= DRIFT_NEGLIGIBLE_RADPS**2:
        return True
    return abs(q - q_next) <= 0.2 * max(q, q_next)


def _implausible(coef: CoefficientSet) -> str:
    """Why a coefficient set cannot be a sensor's (empty if it can): scale factors or
    misalignments beyond 20 %, or an asymmetry too large to compensate."""
    for what, t in (("gyro", coef.gyro), ("accelerometer", coef.accel)):
        e = t.matrix - np.eye(3)
        if not np.all(np.isfinite(e)) or np.max(np.abs(e)) > 0.2:
            return f"a {what} scale factor or misalignment of {np.max(np.abs(e)):.3g}"
        if np.max(np.abs(t.asym)) * np.linalg.norm(np.linalg.inv(t.matrix), 2) >= 0.5:
            return f"a {what} asymmetry of {np.max(np.abs(t.asym)):.3g}"
    return ""


@dataclass(frozen=True)
class _Windows:
    """What the stationary windows of a run show before the first pass (after the input
    coefficients): each sequence's start-window gyro bias, and its end window's apparent
    bias change on the nominal geometry with its white-noise variance and time span."""

    start_bias: np.ndarray  # (n, 3) rad/s
    change: np.ndarray  # (n, 3) rad/s
    var: np.ndarray  # (n, 3) (rad/s)^2
    span_s: np.ndarray  # (n,)

    def first_drift(self, heading_sigma_rad: float, w_ie: float) -> float:
        """The random-walk intensity for the first pass, eq. [20] on the nominal geometry:
        what the windows show of the bias changes, less their white noise and what an
        azimuth error within its prior (and the fixture's milliradian) could explain."""
        explain = (2.0 * w_ie * (heading_sigma_rad + 1e-3)) ** 2  # per axis, (rad/s)^2
        return drift_intensity(list(self.change), list(self.var + explain), list(self.span_s))


def _span(idx: np.ndarray) -> slice:
    """The slice of a window's increment indices (consecutive: the sample times increase),
    so that its data are read as views, not gathered into copies."""
    return slice(int(idx[0]), int(idx[-1]) + 1)


def _window_indices(s: SequenceData) -> tuple[np.ndarray, np.ndarray]:
    """The increments of the start and end windows of a sequence (eq. [1])."""
    return (window_indices(s.t, s.start_window_s, f"sequence {s.key}: start"),
            window_indices(s.t, s.end_window_s, f"sequence {s.key}: end"))


def _first_look(sequences: SeqType[SequenceData],
                windows: SeqType[tuple[np.ndarray, np.ndarray]], site: Site,
                options: ProcessingOptions, coef: CoefficientSet,
                pool: ThreadPoolExecutor) -> _Windows:
    """The start and end windows of every sequence after `coef`: their mean rates less the
    earth rate in the levelled start frame (the end window's turned by the nominal C_End);
    the sequences are looked at on the pool."""
    looks = list(pool.map(lambda s, w: _look(s, w, site, options, coef), sequences, windows))
    sb, ch, var, span = (np.array([look[i] for look in looks]) for i in range(4))
    return _Windows(sb, ch, var, span)


def _look(s: SequenceData, windows: tuple[np.ndarray, np.ndarray], site: Site,
          options: ProcessingOptions, coef: CoefficientSet
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """One sequence of _first_look: start bias, bias change, its variance, time span."""
    means, noise, centre = [], [], []
    for idx in windows:
        k0 = max(int(idx[0]) - 1, 0)
        sl = slice(k0, int(idx[-1]) + 1)
        dt = np.diff(s.t[sl], prepend=s.t[sl][0] - (s.t[1] - s.t[0]))
        dth, dv = coef.apply(s.dtheta[sl], s.dv[sl], dt)
        w = _span(idx - k0)
        t_w = float(np.sum(dt[w]))
        means.append((dth[w].sum(axis=0) / t_w, dv[w].sum(axis=0) / t_w))
        noise.append(np.var(np.diff(dth[w], axis=0), axis=0) / 2.0 / t_w**2 * idx.size)
        centre.append(float(np.mean(s.t[_span(idx)])))
    w_ie = earth_rate_bstrt(s.spec, site, means[0][1], options.measure)
    return (means[0][0] - w_ie,
            means[1][0] - means[0][0] - (s.spec.c_end_start().T - np.eye(3)) @ w_ie,
            noise[0] + noise[1], centre[1] - centre[0])


def sequence_timing(data: SequenceData) -> SequenceTiming:
    """The constant-rate time line of a recorded sequence for the nominal design: its rate,
    window length and the time between the windows not spent turning, as dwell."""
    rate = np.deg2rad(data.rate_dps if data.rate_dps > 0 else 30.0)
    window = data.start_window_s[1] - data.start_window_s[0]
    turning = sum(abs(r.theta) for r in data.spec.rotations) / rate
    between = data.end_window_s[0] - data.start_window_s[1]
    n = len(data.spec.rotations)
    dwell = max(0.0, between - turning) / n
    return SequenceTiming((float(rate),) * n, (float(dwell),) * n, float(window))


def _noise_figures(sequences: SeqType[SequenceData],
                   windows: SeqType[tuple[np.ndarray, np.ndarray]]) -> NoiseFigures | None:
    """Noise figures from the raw data of every stationary window of the run."""
    gyro, accel = [], []
    dts = []
    for s, idxs in zip(sequences, windows, strict=True):
        for idx in map(_span, idxs):
            gyro.append(s.dtheta[idx])
            accel.append(s.dv[idx])
            dts.append(float(np.median(np.diff(s.t[idx]))))
    if not gyro:
        return None
    try:
        return noise_figures(gyro, accel, float(np.median(dts)))
    except ValueError:
        return None
