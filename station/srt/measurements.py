"""Measurements of one sequence from its IMU data, equation [1] (docs/srt-math.md section 4).

From the (compensated) increments of one sequence this module finds the start and end
windows, levels the earth-rate frame with the start window's own accelerometer average,
estimates the sequence's gyro bias from the start window (and, in the drift model, lets it
change linearly to the end window, docs/srt-math-extensions.md eq. [18]), integrates the
attitude (eq. [2]), averages the specific force over both windows in the start frame (the
analytic platform), and forms dA_H and the two down measurements with their noise
covariance, jointly with the end window's gyro average (the "gyro rows" that see the
azimuth of the earth-rate frame, the bias change and the g-sensitivity). The noise and
sensitivity sums themselves are station.srt.linearisation.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from station.srt.attitude import Attitude
from station.srt.drift import DriftGrid, DriftShape, drift_shape, drift_terms
from station.srt.earth import Site
from station.srt.linearisation import (
    SUM_BLOCK_S,
    NoiseModel,
    TrajectorySums,
    accel_window_sensitivity,
    attitude_sensitivity,
    bin_sums,
    data_sensitivity,
    gyro_row_cross_covariance,
    gyro_row_sensitivity,
    heading_attitude,
    heading_sensitivity,
    levelling_sensitivity,
    noise_covariance,
    weighted_rotate,
    window_weight_vector,
)
from station.srt.model import horizontal_axes
from station.srt.rotation import axis_angle, skew
from station.srt.sequences import Sequence

Averaging = Literal["mean", "average_of_averages"]
DownForm = Literal["norm", "projection"]
GyroBiasMode = Literal["drift", "start_window", "none"]
HeadingMode = Literal["orientation", "sequence"]

#: Fewest samples a window may hold.
MIN_WINDOW_SAMPLES = 10
#: Floor on the noise of a window's mean gyro rate when it is used to find the azimuth of
#: the earth-rate frame: what bias drift between the windows may leave, rad/s.
HEADING_RATE_FLOOR_RADPS = 2e-10


class MeasurementError(ValueError):
    """The data of a sequence cannot be measured (window outside the data, gap, ...)."""


@dataclass(frozen=True)
class MeasureOptions:
    """How a sequence is measured (`ProcessingOptions.measure`; its defaults are the
    processing's).

    averaging : plain mean, or average of averages (two cascaded half-window means).
    down_form : "norm" (g - |a|, insensitive to tilt) or "projection" (u_Dwn . a + g).
    gyro_bias : "drift" estimates each sequence's gyro bias from its start window (gyro
        average minus earth rate in the levelled frame) and lets it change linearly to the
        end window by `SoFar.bias_change`, the change solved with the parameters under a
        random-walk prior whose intensity comes from the run's own bias changes
        (docs/srt-math-extensions.md eqs. [18]-[20]); "start_window" keeps the start
        window's bias for the whole sequence; "none" trusts the compensation coefficients.
    level : level the earth-rate frame C_NED^BStrt with the start window's specific force.
    coning : add the two-sample coning correction to the angle increments.
    heading_sigma_rad : uncertainty of the azimuth of the earth-rate frame C_NED^BStrt
        (fixture heading, IMU mounting, axis angle errors; levelling removes only the
        tilt). Its effect on each sequence is added to the measurement covariance, which
        is the same as estimating a per-sequence azimuth error with that prior.
    heading : "orientation" leaves that azimuth error to the solver, which shares one
        azimuth among the sequences that start in the same orientation of the fixture
        (they share the fixture heading, mounting and axis angle errors), from all their
        gyro windows and measurements at once (`SequenceMeasurement.heading_z`);
        "sequence" estimates and removes it here, sequence by sequence.
    g_sensitivity : the sensitivity includes the 9 gyro g-sensitivities (eq. [15]).
    """

    averaging: Averaging = "mean"
    down_form: DownForm = "norm"
    gyro_bias: GyroBiasMode = "drift"
    level: bool = True
    coning: bool = False
    heading_sigma_rad: float = 3e-3
    heading: HeadingMode = "orientation"
    g_sensitivity: bool = False

    def __post_init__(self) -> None:
        if self.gyro_bias == "drift" and (self.heading != "orientation"
                                          or self.heading_sigma_rad <= 0):
            raise ValueError("gyro bias 'drift' needs the azimuth solved per orientation "
                             "(heading 'orientation'); use gyro bias 'start_window' with "
                             "heading 'sequence'")


@dataclass(frozen=True)
class SequenceMeasurement:
    """Measurements of one sequence (eq. [1]) with their quality and noise.

    dA_H : (3,) m/s^2 along B_Strt x, y, z.  down_start, down_end : m/s^2.
    vector : (4,) the solver's measurement vector (dA_H along the two horizontal axes,
        down_start, down_end).  cov : (4, 4) its noise covariance, (m/s^2)^2.
    u_down : (3,) nominal down in B_Strt.  gyro_bias : (3,) rad/s, estimated from the start
        window (in the compensated frame; zero when not estimated).
    c_end : (3, 3) C_BEnd^BStrt from the gyros.
    h : (4, n) the model of eqs. [3]-[5] linearised about this sequence's actual motion
        (`data_sensitivity`), n = 24 or 33 with the g-sensitivities.
    quality : window noise, stillness and counts (JSON-ready).
    """

    key: str
    sequence_id: str
    dA_H: np.ndarray
    down_start: float
    down_end: float
    vector: np.ndarray
    cov: np.ndarray
    u_down: np.ndarray
    gyro_bias: np.ndarray
    c_end: np.ndarray
    h: np.ndarray
    quality: dict[str, Any] = field(default_factory=dict)
    noise: NoiseModel | None = field(default=None, repr=False)
    heading_z: np.ndarray | None = field(default=None, repr=False)  # (3,) rad/s, see NoiseModel
    bias_change: np.ndarray = field(default_factory=lambda: np.zeros(3))  # (3,) rad/s [18]
    # The drift model at the intensity this measurement used, eqs. [18]-[19]: the vector's
    # and the gyro rows' sensitivity to the bias change, the covariance of what it leaves.
    j_db: np.ndarray = field(default_factory=lambda: np.zeros((4, 3)), repr=False)
    z_db: np.ndarray = field(default_factory=lambda: np.eye(3), repr=False)
    drift_cov: np.ndarray = field(default_factory=lambda: np.zeros((4, 4)), repr=False)

    def as_dict(self) -> dict[str, Any]:
        return {
            "key": self.key,
            "id": self.sequence_id,
            "dA_H_mps2": [float(v) for v in self.dA_H],
            "down_start_mps2": float(self.down_start),
            "down_end_mps2": float(self.down_end),
            "sigma_mps2": [float(v) for v in np.sqrt(np.diag(self.cov))],
            "gyro_bias_radps": [float(v) for v in self.gyro_bias],
            "quality": self.quality,
        }


def window_indices(t: np.ndarray, window: tuple[float, float], what: str) -> np.ndarray:
    """Indices of the increments lying inside `window` = (t0, t1), s.

    Increment k covers (t[k-1], t[k]]; it belongs to the window when it starts at or after
    t0 and ends at or before t1 (to a tenth of a sample interval).
    """
    t0, t1 = window
    if not t1 > t0:
        raise MeasurementError(f"{what} window [{t0}, {t1}] is inverted or empty")
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    tol = 0.1 * dt
    starts = np.concatenate([[t[0] - dt], t[:-1]]) if t.size else t
    idx = np.nonzero((starts >= t0 - tol) & (t <= t1 + tol))[0]
    if idx.size < MIN_WINDOW_SAMPLES:
        raise MeasurementError(
            f"{what} window [{t0:g}, {t1:g}] s holds {idx.size} samples of the data "
            f"[{t[0] - dt:g}, {t[-1]:g}] s; at least {MIN_WINDOW_SAMPLES} are needed"
        )
    expected = (t1 - t0) / dt if dt > 0 else idx.size
    if idx.size < 0.95 * expected - 1:
        raise MeasurementError(
            f"{what} window [{t0:g}, {t1:g}] s holds {idx.size} samples, expected "
            f"{expected:.0f}: the data have a gap or do not cover the window"
        )
    return idx


def window_weights(n: int, averaging: Averaging) -> np.ndarray:
    """Averaging weights (n,), summing to 1. "average_of_averages": the mean of the running
    means of half the window (a triangular filter); both have F_Meas = 1/2 (eq. [14])."""
    if averaging == "mean" or n < 4:
        return np.full(n, 1.0 / n)
    half = n // 2
    box = np.full(half, 1.0 / half)
    w = np.convolve(box, np.full(n - half + 1, 1.0 / (n - half + 1)))
    return w / w.sum()


def _align(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation R with R a = b for unit vectors a, b (shape (3, 3))."""
    v = np.cross(a, b)
    c = float(a @ b)
    vx = skew(v)
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def _noise_std(x: np.ndarray) -> np.ndarray:
    """Per-axis white-noise std of stationary samples (n, 3), robust to a slow drift:
    from first differences, std(diff) / sqrt(2)."""
    if x.shape[0] < 3:
        return np.zeros(3)
    return np.std(np.diff(x, axis=0), axis=0, ddof=1) / np.sqrt(2.0)


def earth_rate_bstrt(seq: Sequence, site: Site, a_s_body: np.ndarray,
                      options: MeasureOptions) -> np.ndarray:
    """w_IE^BStrt of eq. [2] with C_NED^BStrt from the fixture, levelled with the start
    window's specific force a_s_body (3,) when options.level."""
    c_ned_b_nom = (site.c_f_ned() @ seq.c_b_f_start()).T
    if options.level:
        u_nom = c_ned_b_nom @ np.array([0.0, 0.0, 1.0])
        u_meas = -a_s_body / np.linalg.norm(a_s_body)
        c_ned_b_nom = _align(u_nom, u_meas) @ c_ned_b_nom
    return c_ned_b_nom @ site.earth_rate_ned()




@dataclass(frozen=True)
class NoiseInput:
    """What `measure` is told about the noise besides what the windows show.

    floor_mps2 : a floor added to every measurement's standard deviation for what the
        linear model leaves out; it keeps noise-free data from getting infinite weight.
    known : (gyro, accel) per-sample white-noise std, (3,) rad and (3,) m/s, to use
        instead of the windows' own scatter (test design on synthetic data).
    """

    floor_mps2: float = 0.0
    known: tuple[np.ndarray, np.ndarray] | None = None


@dataclass(frozen=True)
class SoFar:
    """What the iteration has found so far, for a later pass's measurement of a sequence.

    reuse : an earlier measurement of the same sequence whose noise model and sensitivity
        are taken over (they change only at second order between passes), so only the
        measurements are redone.
    azimuth_rad : azimuth correction of the earth-rate frame (about down).
    bias_change : (3,) rad/s, the change of the gyro bias from the start to the end window
        (gyro_bias "drift", eq. [18]).
    drift_q : the random-walk intensity of the gyro bias, rad^2/s^3 (gyro_bias "drift"):
        the bias is removed as its conditional mean given both windows, eq. [18].
    """

    reuse: SequenceMeasurement | None = None
    azimuth_rad: float = 0.0
    bias_change: np.ndarray | None = None
    drift_q: float = 0.0

    @property
    def noise(self) -> NoiseModel | None:
        return self.reuse.noise if self.reuse is not None else None


def measure(
    key: str,
    seq: Sequence,
    t: np.ndarray,
    dtheta: np.ndarray,
    dv: np.ndarray,
    start_window: tuple[float, float],
    end_window: tuple[float, float],
    site: Site,
    options: MeasureOptions = MeasureOptions(),
    noise: NoiseInput = NoiseInput(),
    so_far: SoFar = SoFar(),
) -> SequenceMeasurement:
    """Measure one sequence (eq. [1]) from compensated increments.

    t : (N,) s, end time of each increment.  dtheta : (N, 3) rad.  dv : (N, 3) m/s.
    start_window, end_window : (t0, t1) s on the same clock as t.
    """
    kept = so_far.noise  # same data, same windows: the noise model of an earlier pass
    span = _Span.of(key, t, dtheta, dv, (start_window, end_window), options.averaging, kept,
                    check_gaps=so_far.reuse is None)
    frame = _StartFrame.of(span, seq, site, options, so_far.azimuth_rad)
    sig_g = kept.sig_gyro if kept is not None else span.noise_std(span.dth, noise.known, 0)
    bias = _BiasModel.of(span, frame, options, so_far, sig_g)
    platform = _Platform.of(span, frame, bias, options)
    m = _MeasuredVector.of(platform, frame, seq, options, site.g)
    nm = kept if kept is not None else _noise_model(span, frame, bias, platform, m, options,
                                                    noise, sig_g, site.g)
    heading = _Heading.of(span, frame, bias, platform, nm, options)
    vector, cov = heading.applied(m.vector, nm, options)
    j_db, z_db, drift_cov = np.zeros((4, 3)), np.eye(3), np.zeros((4, 4))
    if bias.shape is not None and nm.drift_a is not None:
        j_db, z_db, drift_cov = drift_terms(bias.shape, nm.drift_a, m.u, m.h, site.g,
                                            platform.c_e_mean, frame.w_ie)
    return SequenceMeasurement(
        key=key, sequence_id=seq.id, dA_H=m.dA_H, down_start=m.down_s, down_end=m.down_e,
        vector=vector, cov=cov, u_down=m.u_model, gyro_bias=frame.bias, c_end=platform.c_end,
        h=nm.h, quality=_quality(span, frame, bias, platform, nm, heading, site.g),
        noise=nm, heading_z=heading.z, bias_change=bias.d_bias,
        j_db=j_db, z_db=z_db, drift_cov=drift_cov,
    )


@dataclass(frozen=True)
class _Span:
    """The increments of one sequence from the start window's first to the end window's
    last, and where the windows lie in them.

    s_idx, e_idx : the windows' indices in the data.  k0 : the span's first index there.
    t, dth, dv, dt : (n,) times, increments and sample intervals of the span.
    s, e : the windows' indices in the span; w_s, w_e their averaging weights.
    """

    s_idx: np.ndarray
    e_idx: np.ndarray
    k0: int
    t: np.ndarray
    dth: np.ndarray
    dv: np.ndarray
    dt: np.ndarray
    s: np.ndarray
    e: np.ndarray
    w_s: np.ndarray
    w_e: np.ndarray

    @classmethod
    def of(cls, key: str, t: np.ndarray, dtheta: np.ndarray, dv: np.ndarray,
           windows: tuple[tuple[float, float], tuple[float, float]], averaging: Averaging,
           kept: NoiseModel | None, check_gaps: bool) -> _Span:
        if kept is not None:
            s_idx, e_idx = kept.s_idx, kept.e_idx
        else:
            s_idx = window_indices(t, windows[0], f"sequence {key}: start")
            e_idx = window_indices(t, windows[1], f"sequence {key}: end")
            if e_idx[0] <= s_idx[-1]:
                raise MeasurementError(
                    f"sequence {key}: the end window must begin after the start window")
        k0, k1 = int(s_idx[0]), int(e_idx[-1]) + 1
        tt = t[k0:k1]
        before = t[k0 - 1] if k0 > 0 else t[k0] - (t[k0 + 1] - t[k0])
        dt = np.diff(np.concatenate([[before], tt]))
        if check_gaps:
            gaps = int(np.sum(dt > 1.5 * np.median(dt)))
            if gaps:
                raise MeasurementError(f"sequence {key}: {gaps} gap(s) in the sample times")
        s, e = s_idx - k0, e_idx - k0
        return cls(s_idx, e_idx, k0, tt, dtheta[k0:k1], dv[k0:k1], dt, s, e,
                   window_weights(s.size, averaging), window_weights(e.size, averaging))

    @property
    def t_start(self) -> float:
        """Where the attitude integration starts: the start window's first increment's
        beginning, s."""
        return float(self.t[0] - self.dt[0])

    @property
    def t_mid(self) -> np.ndarray:
        """(n,) the middle of each increment, s."""
        return self.t - 0.5 * self.dt

    @property
    def dt_mean(self) -> float:
        return float(np.mean(self.dt))

    def window_mean(self, x: np.ndarray, window: np.ndarray) -> np.ndarray:
        """(3,) the sum of the increments x over a window divided by its length: a mean
        rate (dth) or specific force (dv) in B."""
        return x[window].sum(axis=0) / float(np.sum(self.dt[window]))

    def noise_std(self, x: np.ndarray, known: tuple[np.ndarray, np.ndarray] | None,
                  which: int) -> np.ndarray:
        """(3,) per-sample white-noise std of x (dth or dv) from both windows' scatter, or
        the `known` one (which: 0 gyro, 1 accelerometer)."""
        if known is not None:
            return np.broadcast_to(np.asarray(known[which], dtype=float), (3,))
        return np.sqrt(0.5 * (_noise_std(x[self.s]) ** 2 + _noise_std(x[self.e]) ** 2))


@dataclass(frozen=True)
class _StartFrame:
    """The start window's view of the earth-rate frame and of the gyro bias (eq. [2]).

    a_body : (3,) its mean specific force in B, m/s^2.  u_nom : (3,) down in B_Strt from
    the fixture; u_meas : (3,) down as the start window measures it.  w_ie : (3,) w_IE^BStrt,
    levelled (options.level) and turned about down by the azimuth found so far.
    start_bias : (3,) rad/s, what the start window shows; bias : the one removed (zero for
    gyro_bias "none"); bias_from_start : whether it is the start window's.
    """

    a_body: np.ndarray
    u_nom: np.ndarray
    u_meas: np.ndarray
    w_ie: np.ndarray
    start_bias: np.ndarray
    bias: np.ndarray
    bias_from_start: bool

    @classmethod
    def of(cls, span: _Span, seq: Sequence, site: Site, options: MeasureOptions,
           azimuth_rad: float) -> _StartFrame:
        a_body = span.window_mean(span.dv, span.s)
        c_ned_b_nom = (site.c_f_ned() @ seq.c_b_f_start()).T  # C_NED^BStrt from the fixture
        u_nom = c_ned_b_nom @ np.array([0.0, 0.0, 1.0])
        u_meas = -a_body / np.linalg.norm(a_body)
        w_ie = earth_rate_bstrt(seq, site, a_body, options)  # w_IE^BStrt, eq. [2]
        if azimuth_rad:
            w_ie = axis_angle(u_meas if options.level else u_nom, azimuth_rad) @ w_ie
        start_bias = span.window_mean(span.dth, span.s) - w_ie
        from_start = options.gyro_bias != "none"
        return cls(a_body, u_nom, u_meas, w_ie, start_bias,
                   start_bias if from_start else np.zeros(3), from_start)


@dataclass(frozen=True)
class _BiasModel:
    """The increments with the gyro bias removed: the start window's, and in the drift
    model its change over the sequence given both windows (eq. [18]).

    dth : (n, 3) rad.  d_bias : (3,) rad/s, the change found so far (zero unless "drift").
    grid, shape : the drift model's time bins and shape (None unless "drift").
    """

    dth: np.ndarray
    d_bias: np.ndarray
    grid: DriftGrid | None = None
    shape: DriftShape | None = None

    @classmethod
    def of(cls, span: _Span, frame: _StartFrame, options: MeasureOptions, so_far: SoFar,
           sig_g: np.ndarray) -> _BiasModel:
        drift = options.gyro_bias == "drift"
        d_bias = (np.zeros(3) if so_far.bias_change is None or not drift
                  else np.asarray(so_far.bias_change, dtype=float))
        dth_c = span.dth - np.outer(span.dt, frame.bias)
        if not drift:
            return cls(dth_c, d_bias)
        kept = so_far.noise
        grid = (kept.drift_grid if kept is not None else None) or DriftGrid.build(
            span.t_mid, span.dt, span.dth, span.s.size, span.e.size, span.w_s, span.w_e,
            (np.asarray(sig_g) / span.dt_mean) ** 2)
        shape = drift_shape(grid, so_far.drift_q)
        ramp = shape.mu * d_bias + shape.s0  # (M, 3) rad/s
        if np.max(np.abs(ramp)) * (span.t[-1] - span.t[0]) > 1e-13:  # else below rounding
            dth_c = dth_c - span.dt[:, None] * grid.per_increment(ramp)
        return cls(dth_c, d_bias, grid, shape)


@dataclass(frozen=True)
class _Platform:
    """The analytic platform: the attitude (eq. [2]) and both windows' mean specific force
    in the start frame.

    c_e_mean : (3, 3) the mean of C_B^BStrt over the end window.  c_end : C_BEnd^BStrt at
    the end window's start.  a_s, a_e : (3,) the window averages, m/s^2.
    """

    att: Attitude
    c_e_mean: np.ndarray
    c_end: np.ndarray
    a_s: np.ndarray
    a_e: np.ndarray

    @classmethod
    def of(cls, span: _Span, frame: _StartFrame, bias: _BiasModel,
           options: MeasureOptions) -> _Platform:
        s, e, dt = span.s, span.e, span.dt
        att = Attitude(bias.dth, span.t, span.t_start, frame.w_ie, coning=options.coning)
        c_s = att.matrices_at_middles(s)  # C_B^BStrt where the windows are
        c_e = att.matrices_at_middles(e)
        a_s = weighted_rotate(span.w_s, c_s, span.dv[s] / dt[s, None])
        a_e = weighted_rotate(span.w_e, c_e, span.dv[e] / dt[e, None])
        return cls(att, c_e.mean(axis=0), att.matrix_at_end(int(e[0])), a_s, a_e)


@dataclass(frozen=True)
class _MeasuredVector:
    """dA_H and the two downs (eq. [1]) and the solver's measurement vector.

    u : (3,) down in B_Strt the horizontal projection uses.  u_model : (3,) nominal down,
    h : (2, 3) the horizontal axes of the model.
    """

    u: np.ndarray
    dA_H: np.ndarray
    down_s: float
    down_e: float
    u_model: np.ndarray
    h: np.ndarray
    vector: np.ndarray

    @classmethod
    def of(cls, p: _Platform, frame: _StartFrame, seq: Sequence, options: MeasureOptions,
           g: float) -> _MeasuredVector:
        u = -p.a_s / np.linalg.norm(p.a_s) if options.level else frame.u_nom
        diff = p.a_e - p.a_s
        dA_H = diff - (u @ diff) * u  # eq. [1]
        if options.down_form == "norm":
            down_s = g - float(np.linalg.norm(p.a_s))
            down_e = g - float(np.linalg.norm(p.a_e))
        else:
            down_s = float(frame.u_nom @ p.a_s) + g
            down_e = float(frame.u_nom @ p.a_e) + g
        u_model = seq.u_down_start()
        h = horizontal_axes(u_model)
        vector = np.array([h[0] @ dA_H, h[1] @ dA_H, down_s, down_e])
        return cls(u, dA_H, down_s, down_e, u_model, h, vector)


def _noise_model(span: _Span, frame: _StartFrame, bias: _BiasModel, p: _Platform,
                 m: _MeasuredVector, options: MeasureOptions, noise: NoiseInput,
                 sig_g: np.ndarray, g: float) -> NoiseModel:
    """The sequence's noise covariance and sensitivities about its measured motion
    (docs/srt-math.md sections 11.1, 11.2, 11.4; eqs. [15], [17], [18])."""
    s, e, dt, dt_mean = span.s, span.e, span.dt, span.dt_mean
    u, h, w_ie, from_start = m.u, m.h, frame.w_ie, frame.bias_from_start
    sig_a = span.noise_std(span.dv, noise.known, 1)
    block = max(1, int(SUM_BLOCK_S / dt_mean))
    ts = TrajectorySums.build(p.att, bias.dth, span.dv / dt[:, None], s, e, span.w_s,
                              span.w_e, dt, block, dtheta_abs=span.dth)
    cov = noise_covariance(ts, sig_g, sig_a / dt_mean, u, h, g, from_start)
    cov = cov + np.eye(4) * noise.floor_mps2**2
    var_z = sig_g**2 * (1.0 / s.size + 1.0 / e.size) / dt_mean**2
    drift_a = None
    if bias.grid is not None:  # sum of W_k C_k dt_k over each drift bin
        drift_a = bin_sums(bias.grid.bin_of, np.arange(span.t.size) // block, ts.c,
                           window_weight_vector(span.t.size, s, e, span.w_s, span.w_e) * dt,
                           bias.grid.t.size)
    df = span.window_mean(span.dv, e) - frame.a_body
    phi = attitude_sensitivity(ts, from_start, options.g_sensitivity)
    accel_sums = accel_window_sensitivity(ts)
    h_data = data_sensitivity(ts, u, h, g, from_start, options.g_sensitivity, phi,
                              accel_sums)
    # The gyro rows see an azimuth error directly and through the attitude error it
    # leaves by the end window (C_End^T (phi x w_IE), see gyro_row_sensitivity).
    c_e_mean = p.c_e_mean
    j_z = ((c_e_mean.T - np.eye(3)) @ np.cross(u, w_ie)
           + c_e_mean.T @ np.cross(heading_attitude(ts, u, w_ie, from_start), w_ie))
    a_z = gyro_row_sensitivity(phi, c_e_mean, w_ie, df, ts.e_abs - ts.s_abs)
    if options.level:  # accelerometer errors tilt the levelled earth-rate frame
        t_vec, t_z = levelling_sensitivity(accel_sums[0], ts, u, h, g, w_ie, c_e_mean,
                                           from_start, h_data.shape[1])
        h_data, a_z = h_data + t_vec, a_z + t_z
    t_mid = span.t_mid
    span_s = float(span.w_e @ t_mid[e]) - float(span.w_s @ t_mid[s])
    return NoiseModel(
        cov=cov, h=h_data, j_psi=heading_sensitivity(ts, u, h, g, w_ie, from_start),
        j_z=j_z, var_z=var_z + HEADING_RATE_FLOOR_RADPS**2,
        sig_gyro=np.asarray(sig_g), sig_accel=np.asarray(sig_a),
        s_idx=span.s_idx, e_idx=span.e_idx,
        cross=gyro_row_cross_covariance(ts, sig_g, u, h, g, from_start, dt_mean),
        df=df, span_s=span_s, a_z=a_z, drift_grid=bias.grid, drift_a=drift_a,
    )


@dataclass(frozen=True)
class _Heading:
    """The azimuth of the earth-rate frame (levelling fixes only its tilt): estimated from
    the end window's gyro average where the rotation makes it visible, else its prior.

    psi, var_psi : the estimate here (heading "sequence"), rad, and its variance (the
    prior's when not estimated).  z : (3,) rad/s, the gyro rows: the end window's rate
    less the start window's bias, the earth rate and the bias change found so far (eq.
    [17]); zero without a gyro bias or an azimuth prior.
    """

    psi: float
    var_psi: float
    z: np.ndarray

    @classmethod
    def of(cls, span: _Span, frame: _StartFrame, bias: _BiasModel, p: _Platform,
           nm: NoiseModel, options: MeasureOptions) -> _Heading:
        psi, var_psi = 0.0, options.heading_sigma_rad**2
        z = np.zeros(3)
        if options.gyro_bias != "none" and var_psi > 0:
            # The end window's rate less the start window's bias shows the earth-rate
            # error, the bias change and the g-sensitivity (eq. [17]); less the change
            # found so far.
            w_end = span.window_mean(span.dth, span.e) - frame.start_bias
            z = w_end - p.c_e_mean.T @ frame.w_ie - bias.d_bias
            if options.heading == "sequence":
                info = float(np.sum(nm.j_z**2 / nm.var_z)) + 1.0 / var_psi
                psi = float(np.sum(nm.j_z * z / nm.var_z)) / info
                var_psi = 1.0 / info
        return cls(psi, var_psi, z)

    def applied(self, vector: np.ndarray, nm: NoiseModel, options: MeasureOptions
                ) -> tuple[np.ndarray, np.ndarray]:
        """The measurement vector and its covariance with the azimuth estimated here
        removed and its variance added (heading "sequence"); else as measured."""
        if options.heading != "sequence":
            return vector, nm.cov
        return (vector - self.psi * nm.j_psi,
                nm.cov + self.var_psi * np.outer(nm.j_psi, nm.j_psi))


def _quality(span: _Span, frame: _StartFrame, bias: _BiasModel, p: _Platform,
             nm: NoiseModel, heading: _Heading, g: float) -> dict[str, Any]:
    """Window noise, stillness and counts of one measured sequence (JSON-ready)."""
    s, e, dt, dt_mean = span.s, span.e, span.dt, span.dt_mean
    rate_s = bias.dth[s] / dt[s, None]
    rate_e = bias.dth[e] / dt[e, None]
    c_end_last = p.att.matrix_at_end(int(span.t.size - 1))
    c_end = p.c_end
    turned = np.linalg.norm(np.array([c_end_last[2, 1] - c_end[2, 1],
                                      c_end[2, 0] - c_end_last[2, 0],
                                      c_end_last[1, 0] - c_end[1, 0]])) / 2.0
    return {
        "samples": int(span.t.size),
        "start_window_samples": int(s.size),
        "end_window_samples": int(e.size),
        "sample_interval_s": dt_mean,
        "gyro_noise_radps": (nm.sig_gyro / dt_mean).tolist(),
        "accel_noise_mps2": (nm.sig_accel / dt_mean).tolist(),
        "start_max_rate_radps": float(np.max(np.linalg.norm(rate_s - rate_s.mean(0), axis=1))),
        "end_max_rate_radps": float(np.max(np.linalg.norm(rate_e - rate_e.mean(0), axis=1))),
        "end_window_rotation_rad": float(turned),
        "tilt_from_nominal_rad": float(np.arccos(np.clip(frame.u_nom @ frame.u_meas,
                                                         -1.0, 1.0))),
        "gravity_residual_mps2": float(np.linalg.norm(p.a_s) - g),
        "heading_error_rad": heading.psi,
        "start_window_gyro_bias_radps": frame.start_bias.tolist(),
        "heading_sigma_rad": float(np.sqrt(heading.var_psi)),
        "gyro_bias_change_radps": bias.d_bias.tolist(),
    }
