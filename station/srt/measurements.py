"""Measurements of one sequence from its IMU data, equation [1] (docs/srt-math.md section 4).

From the (compensated) increments of one sequence this module finds the start and end
windows, levels the earth-rate frame with the start window's own accelerometer average,
estimates the sequence's gyro bias from the start window (and, in the drift model, lets it
change linearly to the end window, docs/srt-math-extensions.md eq. [18]), integrates the
attitude (eq. [2]), averages the specific force over both windows in the start frame (the
analytic platform), and forms dA_H and the two down measurements with their noise
covariance, jointly with the end window's gyro average (the "gyro rows" that see the
azimuth of the earth-rate frame, the bias change and the g-sensitivity).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from station.srt.attitude import Attitude
from station.srt.drift import DriftGrid, DriftShape, drift_shape, drift_terms
from station.srt.earth import Site
from station.srt.model import horizontal_axes
from station.srt.params import ALL_NAMES, N_PARAMS, PARAM_NAMES, ErrorMatrices
from station.srt.rotation import axis_angle, skew
from station.srt.sequences import Sequence

Averaging = Literal["mean", "average_of_averages"]
DownForm = Literal["norm", "projection"]
GyroBiasMode = Literal["drift", "start_window", "none"]

#: Fewest samples a window may hold.
MIN_WINDOW_SAMPLES = 10
#: Floor on the noise of a window's mean gyro rate when it is used to find the azimuth of
#: the earth-rate frame: what bias drift between the windows may leave, rad/s.
HEADING_RATE_FLOOR_RADPS = 2e-10
#: Length of the blocks over which the noise and sensitivity sums evaluate the attitude, s.
SUM_BLOCK_S = 0.004


class MeasurementError(ValueError):
    """The data of a sequence cannot be measured (window outside the data, gap, ...)."""


@dataclass(frozen=True)
class MeasureOptions:
    """How a sequence is measured.

    averaging : plain mean, or average of averages (two cascaded half-window means).
    down_form : "norm" (g - |a|, insensitive to tilt) or "projection" (u_Dwn . a + g).
    gyro_bias : "start_window" estimates the gyro bias of each sequence from its start
        window (gyro average minus earth rate in the levelled frame); "drift" does the same
        and lets the bias change linearly from the start to the end window by `bias_change`
        of `measure` (found by the solver, eq. [18]); "none" trusts the compensation
        coefficients.
    level : level the earth-rate frame C_NED^BStrt with the start window's specific force.
    coning : add the two-sample coning correction to the angle increments.
    heading_sigma_rad : uncertainty of the azimuth of the earth-rate frame C_NED^BStrt
        (fixture heading, IMU mounting, axis angle errors; levelling removes only the
        tilt). Its effect on each sequence is added to the measurement covariance, which
        is the same as estimating a per-sequence azimuth error with that prior.
    heading : "sequence" estimates and removes that azimuth error here, sequence by
        sequence; "solver" leaves it to the solver, which shares one azimuth among the
        sequences that start in the same orientation (`SequenceMeasurement.heading_z`).
    g_sensitivity : the sensitivity includes the 9 gyro g-sensitivities (eq. [15]).
    """

    averaging: Averaging = "mean"
    down_form: DownForm = "norm"
    gyro_bias: GyroBiasMode = "start_window"
    level: bool = True
    coning: bool = False
    heading_sigma_rad: float = 3e-3
    heading: Literal["sequence", "solver"] = "sequence"
    g_sensitivity: bool = False

    def __post_init__(self) -> None:
        if self.gyro_bias == "drift" and self.heading == "sequence":
            raise ValueError("the gyro-bias drift model needs the azimuth of the earth-rate "
                             "frame solved with the parameters (heading 'solver'): the end "
                             "window's gyro average cannot give both")


@dataclass(frozen=True)
class NoiseModel:
    """What a sequence's first measurement learned about its noise and sensitivity, reused
    by later passes of the iteration (they change only at second order between passes).

    cov : (4, 4) measurement covariance before the azimuth term.  h : (4, n) sensitivity
    to the n = 24 parameters (33 with the g-sensitivities, eq. [15]).
    j_psi : (4,) effect of an azimuth error.  j_z : (3,) its effect on the end-window gyro
    average, var_z : (3,) that average's noise variance.  sig_gyro, sig_accel : (3,)
    per-sample noise std (rad, m/s).
    cross : (4, 3) covariance of the white noise of the measurement vector with that of the
        gyro rows (the same samples feed both).
    df : (3,) end minus start window mean specific force in B, m/s^2: the gyro rows see
        G df (eq. [17]).
    drift_grid : the time bins of the drift model (eq. [18]); drift_a : (M, 3, 3) the sum
        of W_k C_k dt_k over each bin.  span_s : time between the centres of the two
        windows, s.
    """

    cov: np.ndarray
    h: np.ndarray
    j_psi: np.ndarray
    j_z: np.ndarray
    var_z: np.ndarray
    sig_gyro: np.ndarray
    sig_accel: np.ndarray
    s_idx: np.ndarray  # the windows' sample indices in the data
    e_idx: np.ndarray
    cross: np.ndarray = field(default_factory=lambda: np.zeros((4, 3)))
    df: np.ndarray = field(default_factory=lambda: np.zeros(3))
    span_s: float = 0.0
    a_z: np.ndarray | None = None  # (3, n) sensitivity of the gyro rows to the parameters
    drift_grid: DriftGrid | None = None
    drift_a: np.ndarray | None = None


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
    model_floor_mps2: float = 0.0,
    known_noise: tuple[np.ndarray, np.ndarray] | None = None,
    reuse: SequenceMeasurement | None = None,
    azimuth_rad: float = 0.0,
    bias_change: np.ndarray | None = None,
    drift_q: float = 0.0,
) -> SequenceMeasurement:
    """Measure one sequence (eq. [1]) from compensated increments.

    t : (N,) s, end time of each increment.  dtheta : (N, 3) rad.  dv : (N, 3) m/s.
    start_window, end_window : (t0, t1) s on the same clock as t.
    model_floor_mps2 : a floor added to every measurement's standard deviation for what the
        linear model leaves out; it keeps noise-free data from getting infinite weight.
    known_noise : (gyro, accel) per-sample white-noise std, (3,) rad and (3,) m/s, to use
        instead of the windows' own scatter (test design on synthetic data).
    reuse : an earlier measurement of the same sequence whose noise model and sensitivity
        are taken over (the iteration's later passes), so only the measurements are redone.
    azimuth_rad : azimuth correction of the earth-rate frame (about down) found so far.
    bias_change : (3,) rad/s, the change of the gyro bias from the start to the end window
        found so far (gyro_bias "drift", eq. [18]).
    drift_q : the random-walk intensity of the gyro bias, rad^2/s^3 (gyro_bias "drift"):
        the bias is removed as its conditional mean given both windows, eq. [18].
    """
    g = site.g
    if reuse is not None and reuse.noise is not None:  # same data, same windows
        s_idx, e_idx = reuse.noise.s_idx, reuse.noise.e_idx
    else:
        s_idx = window_indices(t, start_window, f"sequence {key}: start")
        e_idx = window_indices(t, end_window, f"sequence {key}: end")
        if e_idx[0] <= s_idx[-1]:
            raise MeasurementError(
                f"sequence {key}: the end window must begin after the start window")
    k0, k1 = int(s_idx[0]), int(e_idx[-1]) + 1
    tt, dth, dvv = t[k0:k1], dtheta[k0:k1], dv[k0:k1]
    s_loc, e_loc = s_idx - k0, e_idx - k0
    dt_all = np.diff(np.concatenate([[t[k0 - 1] if k0 > 0 else t[k0] - (t[k0 + 1] - t[k0])], tt]))
    t_start = float(tt[0] - dt_all[0])
    if reuse is None:
        gaps = int(np.sum(dt_all > 1.5 * np.median(dt_all)))
        if gaps:
            raise MeasurementError(f"sequence {key}: {gaps} gap(s) in the sample times")

    # Start window: levelled down direction and gyro bias.
    t_s = float(np.sum(dt_all[s_loc]))
    a_s_body = dvv[s_loc].sum(axis=0) / t_s
    c_ned_b_nom = (site.c_f_ned() @ seq.c_b_f_start()).T  # C_NED^BStrt from the fixture
    u_nom = c_ned_b_nom @ np.array([0.0, 0.0, 1.0])
    u_meas = -a_s_body / np.linalg.norm(a_s_body)
    w_ie = earth_rate_bstrt(seq, site, a_s_body, options)  # w_IE^BStrt, eq. [2]
    if azimuth_rad:
        w_ie = axis_angle(u_meas if options.level else u_nom, azimuth_rad) @ w_ie
    bias_from_start = options.gyro_bias != "none"
    start_bias = dth[s_loc].sum(axis=0) / t_s - w_ie  # what the start window shows
    bias = start_bias if bias_from_start else np.zeros(3)
    w_s = window_weights(s_loc.size, options.averaging)
    w_e = window_weights(e_loc.size, options.averaging)
    t_mid = tt - 0.5 * dt_all
    t_sc, t_ec = float(w_s @ t_mid[s_loc]), float(w_e @ t_mid[e_loc])
    dt_mean = float(np.mean(dt_all))
    if reuse is not None and reuse.noise is not None:
        sig_g = reuse.noise.sig_gyro
    elif known_noise is None:  # from the windows' own scatter
        sig_g = np.sqrt(0.5 * (_noise_std(dth[s_loc]) ** 2 + _noise_std(dth[e_loc]) ** 2))
    else:
        sig_g = np.broadcast_to(np.asarray(known_noise[0], dtype=float), (3,))
    drift = options.gyro_bias == "drift"
    d_bias = (np.zeros(3) if bias_change is None or not drift
              else np.asarray(bias_change, dtype=float))
    dth_c = dth - np.outer(dt_all, bias)
    grid: DriftGrid | None = None
    shape: DriftShape | None = None
    if drift:  # the bias over the sequence given both windows, eq. [18]
        grid = (reuse.noise.drift_grid if reuse is not None and reuse.noise is not None
                else None) or DriftGrid.build(t_mid, dt_all, dth, s_loc.size, e_loc.size,
                                              w_s, w_e, (np.asarray(sig_g) / dt_mean) ** 2)
        shape = drift_shape(grid, drift_q)
        ramp = shape.mu * d_bias + shape.s0  # (M, 3) rad/s
        if np.max(np.abs(ramp)) * (tt[-1] - tt[0]) > 1e-13:  # else below rounding
            dth_c = dth_c - dt_all[:, None] * grid.per_increment(ramp)

    # Attitude, eq. [2], and the specific force of both windows in the start frame.
    att = Attitude(dth_c, tt, t_start, w_ie, coning=options.coning)
    c_s = att.matrices_at_middles(s_loc)  # C_B^BStrt where the windows are
    c_e = att.matrices_at_middles(e_loc)
    c_end_att = att.matrix_at_end(int(e_loc[0]))  # C_BEnd^BStrt at the end window start
    f_s = dvv[s_loc] / dt_all[s_loc, None]
    f_e = dvv[e_loc] / dt_all[e_loc, None]
    a_s = weighted_rotate(w_s, c_s, f_s)  # analytic-platform window averages
    a_e = weighted_rotate(w_e, c_e, f_e)

    u = -a_s / np.linalg.norm(a_s) if options.level else u_nom
    diff = a_e - a_s
    dA_H = diff - (u @ diff) * u  # eq. [1]
    if options.down_form == "norm":
        down_s = g - float(np.linalg.norm(a_s))
        down_e = g - float(np.linalg.norm(a_e))
    else:
        down_s = float(u_nom @ a_s) + g
        down_e = float(u_nom @ a_e) + g
    u_model = seq.u_down_start()
    h = horizontal_axes(u_model)
    vector = np.array([h[0] @ dA_H, h[1] @ dA_H, down_s, down_e])

    if reuse is not None and reuse.noise is not None:
        nm = reuse.noise
    else:
        if known_noise is None:  # from the windows' own scatter
            sig_a = np.sqrt(0.5 * (_noise_std(dvv[s_loc]) ** 2 + _noise_std(dvv[e_loc]) ** 2))
        else:
            sig_a = np.broadcast_to(np.asarray(known_noise[1], dtype=float), (3,))
        block = max(1, int(SUM_BLOCK_S / dt_mean))
        ts = TrajectorySums.build(att, dth_c, dvv / dt_all[:, None], s_loc, e_loc, w_s, w_e,
                                  dt_all, block, dtheta_abs=dth)
        cov = noise_covariance(ts, sig_g, sig_a / dt_mean, u, h, g, bias_from_start)
        cov = cov + np.eye(4) * model_floor_mps2**2
        var_z = sig_g**2 * (1.0 / s_loc.size + 1.0 / e_loc.size) / dt_mean**2
        drift_a = None
        if grid is not None:  # sum of W_k C_k dt_k over each drift bin
            drift_a = _bin_sums(grid.bin_of, np.arange(tt.size) // block, ts.c,
                                _window_weight_vector(tt.size, s_loc, e_loc, w_s, w_e) * dt_all,
                                grid.t.size)
        df = dvv[e_loc].sum(axis=0) / float(np.sum(dt_all[e_loc])) - a_s_body
        phi = attitude_sensitivity(ts, bias_from_start, options.g_sensitivity)
        accel_sums = accel_window_sensitivity(ts)
        h_data = data_sensitivity(ts, u, h, g, bias_from_start, options.g_sensitivity, phi,
                                  accel_sums)
        j_z = ((c_e.mean(axis=0).T - np.eye(3)) @ np.cross(u, w_ie)
               + c_e.mean(axis=0).T @ np.cross(heading_attitude(ts, u, w_ie, bias_from_start),
                                               w_ie))
        a_z = gyro_row_sensitivity(phi, c_e.mean(axis=0), w_ie, df, ts.e_abs - ts.s_abs)
        if options.level:  # accelerometer errors tilt the levelled earth-rate frame
            t_vec, t_z = levelling_sensitivity(accel_sums[0], ts, u, h, g, w_ie,
                                               c_e.mean(axis=0), bias_from_start,
                                               h_data.shape[1])
            h_data, a_z = h_data + t_vec, a_z + t_z
        nm = NoiseModel(
            cov=cov,
            h=h_data,
            j_psi=heading_sensitivity(ts, u, h, g, w_ie, bias_from_start),
            # The gyro rows see an azimuth error directly and through the attitude error
            # it leaves by the end window (C_End^T (phi x w_IE), see gyro_row_sensitivity).
            j_z=j_z,
            var_z=var_z + HEADING_RATE_FLOOR_RADPS**2,
            sig_gyro=np.asarray(sig_g), sig_accel=np.asarray(sig_a),
            s_idx=s_idx, e_idx=e_idx,
            cross=gyro_row_cross_covariance(ts, sig_g, u, h, g, bias_from_start, dt_mean),
            df=df, span_s=t_ec - t_sc, a_z=a_z, drift_grid=grid, drift_a=drift_a,
        )

    # Azimuth of the earth-rate frame (levelling fixes only its tilt): estimated from the
    # end window's gyro average where the rotation makes it visible, else its prior.
    psi, var_psi = 0.0, options.heading_sigma_rad**2
    z = np.zeros(3)
    if options.gyro_bias != "none" and var_psi > 0:
        # The end window's rate less the start window's bias shows the earth-rate error,
        # the bias change and the g-sensitivity (eq. [17]); less the change found so far.
        w_end = dth[e_loc].sum(axis=0) / float(np.sum(dt_all[e_loc])) - start_bias
        z = w_end - c_e.mean(axis=0).T @ w_ie - d_bias
        if options.heading == "sequence":
            info = float(np.sum(nm.j_z**2 / nm.var_z)) + 1.0 / var_psi
            psi = float(np.sum(nm.j_z * z / nm.var_z)) / info
            var_psi = 1.0 / info
    if options.heading == "sequence":
        vector = vector - psi * nm.j_psi
        cov = nm.cov + var_psi * np.outer(nm.j_psi, nm.j_psi)
    else:
        cov = nm.cov

    # Quality figures.
    rate_s = dth_c[s_loc] / dt_all[s_loc, None]
    rate_e = dth_c[e_loc] / dt_all[e_loc, None]
    c_end_last = att.matrix_at_end(int(k1 - k0 - 1))
    drift = np.linalg.norm(np.array([c_end_last[2, 1] - c_end_att[2, 1],
                                     c_end_att[2, 0] - c_end_last[2, 0],
                                     c_end_last[1, 0] - c_end_att[1, 0]])) / 2.0
    quality = {
        "samples": int(k1 - k0),
        "start_window_samples": int(s_loc.size),
        "end_window_samples": int(e_loc.size),
        "sample_interval_s": dt_mean,
        "gyro_noise_radps": (nm.sig_gyro / dt_mean).tolist(),
        "accel_noise_mps2": (nm.sig_accel / dt_mean).tolist(),
        "start_max_rate_radps": float(np.max(np.linalg.norm(rate_s - rate_s.mean(0), axis=1))),
        "end_max_rate_radps": float(np.max(np.linalg.norm(rate_e - rate_e.mean(0), axis=1))),
        "end_window_rotation_rad": float(drift),
        "tilt_from_nominal_rad": float(np.arccos(np.clip(u_nom @ u_meas, -1.0, 1.0))),
        "gravity_residual_mps2": float(np.linalg.norm(a_s) - g),
        "heading_error_rad": psi,
        "start_window_gyro_bias_radps": start_bias.tolist(),
        "heading_sigma_rad": float(np.sqrt(var_psi)),
        "gyro_bias_change_radps": d_bias.tolist(),
    }
    j_db, z_db, drift_cov = np.zeros((4, 3)), np.eye(3), np.zeros((4, 4))
    if shape is not None and nm.drift_a is not None:
        j_db, z_db, drift_cov = drift_terms(shape, nm.drift_a, u, h, g, c_e.mean(axis=0), w_ie)
    return SequenceMeasurement(
        key=key, sequence_id=seq.id, dA_H=dA_H, down_start=down_s, down_end=down_e,
        vector=vector, cov=cov, u_down=u_model, gyro_bias=bias, c_end=c_end_att,
        h=nm.h, quality=quality, noise=nm, heading_z=z, bias_change=d_bias,
        j_db=j_db, z_db=z_db, drift_cov=drift_cov,
    )


@dataclass(frozen=True)
class TrajectorySums:
    """Per-sample quantities of one sequence summed over short blocks of samples.

    The noise and sensitivity sums below are integrals over the sequence of smooth
    functions of the attitude; evaluating the attitude once per block of a few
    milliseconds (C at the block centre, everything else summed exactly) changes them by
    (block rotation)^2 / 24, below 1e-6 relative, and makes them 4-8x cheaper at 1-2 kHz.

    c : (M, 3, 3) C_B^BStrt at block centres.  w, w2, wdt : (M,) sums of W_k, W_k^2 and
    W_k dt_k, with W_k the weight of increment k in (end - start window average) of the
    attitude error.  w_in_s : (M,) sum of W_k over the start window.  s2, e2 : (M,) sums of
    the squared window weights.  w_dth, w_adth : (M, 3) sums of W_k dtheta_k and
    W_k |dtheta_k|.  s_f, s_af, s_1 (e_f, e_af, e_1) : start (end) window sums of w_k f_k,
    w_k |f_k| and w_k, f being the specific force in B.  t_s : start window length, s;
    n_s : its sample count; s_sum, s_abs : (3,) its mean rate and mean |rate| of the gyros.
    w_dv : (M, 3) sums of W_k dv_k (dv = f dt).  s_fmean : (3,) the start window's mean
    specific force, m/s^2.  w_in_e : (M,) sums of W_k over the end window.  n_e : the end
    window's sample count.  e_abs : (3,) the end window's mean
    |rate| of the gyros (s_abs likewise for the start window), from the increments whose
    signs the asymmetry compensation sees.
    """

    c: np.ndarray
    w: np.ndarray
    w2: np.ndarray
    wdt: np.ndarray
    w_in_s: np.ndarray
    s2: np.ndarray
    e2: np.ndarray
    w_dth: np.ndarray
    w_adth: np.ndarray
    s_f: np.ndarray
    s_af: np.ndarray
    s_1: np.ndarray
    e_f: np.ndarray
    e_af: np.ndarray
    e_1: np.ndarray
    t_s: float
    n_s: int
    s_sum: np.ndarray
    s_abs: np.ndarray
    w_dv: np.ndarray
    s_fmean: np.ndarray
    w_in_e: np.ndarray
    n_e: int
    e_abs: np.ndarray

    @classmethod
    def build(
        cls,
        att: Attitude,
        dtheta: np.ndarray,
        f: np.ndarray,
        s_loc: np.ndarray,
        e_loc: np.ndarray,
        w_s: np.ndarray,
        w_e: np.ndarray,
        dt: np.ndarray,
        block: int,
        dtheta_abs: np.ndarray | None = None,
    ) -> TrajectorySums:
        """From the sequence's attitude, its increments dtheta (N, 3),
        specific force f (N, 3), the window indices and weights and dt (N,). dtheta_abs
        (N, 3): the
        increments whose signs the asymmetry compensation sees (the compensated data
        before the sequence's own bias is removed; default dtheta)."""
        n = dtheta.shape[0]
        big_w = _window_weight_vector(n, s_loc, e_loc, w_s, w_e)
        m = -(-n // block)
        bins = np.arange(n) // block

        def binsum(rows: list[np.ndarray], at: np.ndarray | None = None) -> np.ndarray:
            where = bins if at is None else bins[at]
            return np.array([np.bincount(where, weights=r, minlength=m) for r in rows])

        abs_dth = np.abs(dtheta if dtheta_abs is None else dtheta_abs)
        wdt = big_w * dt
        full = binsum([big_w, big_w**2, wdt,
                       *(big_w * dtheta.T), *(big_w * abs_dth.T), *(wdt * f.T)])
        fs, fas = f[s_loc].T, np.abs(f[s_loc]).T
        start = binsum([big_w[s_loc], w_s**2, *(w_s * fs), *(w_s * fas), w_s], s_loc)
        fe, fae = f[e_loc].T, np.abs(f[e_loc]).T
        end = binsum([w_e**2, *(w_e * fe), *(w_e * fae), w_e, big_w[e_loc]], e_loc)
        centre = np.minimum(np.arange(m) * block + block // 2, n - 1)
        t_s = float(np.sum(dt[s_loc]))
        return cls(
            c=att.matrices_at_middles(centre),
            w=full[0], w2=full[1], wdt=full[2], w_dth=full[3:6].T, w_adth=full[6:9].T,
            w_in_s=start[0], s2=start[1], s_f=start[2:5].T, s_af=start[5:8].T, s_1=start[8],
            e2=end[0], e_f=end[1:4].T, e_af=end[4:7].T, e_1=end[7],
            t_s=t_s, n_s=int(s_loc.size),
            s_sum=dtheta[s_loc].sum(axis=0) / t_s, s_abs=abs_dth[s_loc].sum(axis=0) / t_s,
            w_dv=full[9:12].T, s_fmean=(f[s_loc] * dt[s_loc, None]).sum(axis=0) / t_s,
            w_in_e=end[8], n_e=int(e_loc.size),
            e_abs=abs_dth[e_loc].sum(axis=0) / float(np.sum(dt[e_loc])),
        )


def noise_covariance(
    ts: TrajectorySums,
    sig_gyro: np.ndarray,
    sig_accel: np.ndarray,
    u: np.ndarray,
    h: np.ndarray,
    g: float,
    bias_from_start: bool,
) -> np.ndarray:
    """Covariance (4, 4) of the measurement vector from white sensor noise.

    sig_gyro : (3,) rad per increment (angle random walk); sig_accel : (3,) m/s^2 per
    sample (velocity random walk / sqrt(dt)). The attitude error of the end-minus-start
    window averages is sum_k M_k n_k with M_k = W_k C_k - [k in start] P / T_S, W_k the
    weight of increment k in (end average - start average), P = sum_j W_j C_j dt_j (the
    gyro-bias estimate's leverage).
    """
    c = ts.c
    sg2 = sig_gyro**2
    cov_phi = weighted_congruence(ts.w2, c, sg2)  # sum_k W_k^2 C_k diag(sg2) C_k^T
    if bias_from_start:
        p = weighted_sum(ts.wdt, c)
        cross = (weighted_sum(ts.w_in_s / ts.t_s, c) * sg2) @ p.T
        cov_phi = cov_phi - cross - cross.T + (ts.n_s / ts.t_s**2) * (p * sg2) @ p.T
    sa2 = sig_accel**2
    cov_as = weighted_congruence(ts.s2, c, sa2)
    cov_ae = weighted_congruence(ts.e2, c, sa2)
    proj = np.eye(3) - np.outer(u, u)
    j_s = np.vstack([-(h @ proj), u[None, :], np.zeros((1, 3))])
    j_e = np.vstack([h @ proj, np.zeros((1, 3)), u[None, :]])
    j_phi = np.vstack([g * (h @ skew(u)), np.zeros((2, 3))])
    return j_s @ cov_as @ j_s.T + j_e @ cov_ae @ j_e.T + j_phi @ cov_phi @ j_phi.T


def gyro_row_cross_covariance(
    ts: TrajectorySums, sig_gyro: np.ndarray, u: np.ndarray, h: np.ndarray, g: float,
    bias_from_start: bool, dt: float,
) -> np.ndarray:
    """Covariance (4, 3) of the measurement vector's white noise with that of the gyro rows
    z = (end-window mean rate) - (start-window mean rate), which share their samples.

    The attitude noise is sum_k M_k n_k (see `noise_covariance`) and z = sum_k c_k n_k with
    c_k = 1 / T_E in the end window and -1 / T_S in the start window, so the covariance is
    sum_k M_k diag(sig^2) c_k.
    """
    c = ts.c
    sg2 = np.asarray(sig_gyro, dtype=float) ** 2
    t_e = ts.n_e * dt
    m = weighted_sum(ts.w_in_e, c) / t_e - weighted_sum(ts.w_in_s, c) / ts.t_s
    if bias_from_start:
        m = m + (ts.n_s / ts.t_s**2) * weighted_sum(ts.wdt, c)
    j_phi = np.vstack([g * (h @ skew(u)), np.zeros((2, 3))])
    return j_phi @ (m * sg2)


def weighted_sum(w: np.ndarray, c: np.ndarray) -> np.ndarray:
    """sum_k w_k C_k, (3, 3), of w (N,) and C (N, 3, 3), as one matrix product."""
    return (w @ c.reshape(-1, 9)).reshape(3, 3)


def weighted_outer(w: np.ndarray, c: np.ndarray, x: np.ndarray) -> np.ndarray:
    """T[i, a, b] = sum_k w_k C_k[i, a] x_k[b], (3, 3, 3), as one matrix product."""
    return ((c.reshape(-1, 9) * w[:, None]).T @ x).reshape(3, 3, 3)


def outer_sum(c: np.ndarray, x: np.ndarray) -> np.ndarray:
    """T[i, a, b] = sum_k C_k[i, a] x_k[b], (3, 3, 3)."""
    return (c.reshape(-1, 9).T @ x).reshape(3, 3, 3)


def diag_sum(c: np.ndarray, x: np.ndarray) -> np.ndarray:
    """T[i, a] = sum_k C_k[i, a] x_k[a], (3, 3)."""
    return (c * x[:, None, :]).sum(axis=0)


def weighted_rotate(w: np.ndarray, c: np.ndarray, x: np.ndarray) -> np.ndarray:
    """sum_k w_k C_k x_k, (3,): the weighted average of body vectors in the start frame."""
    return np.einsum("iaa->i", weighted_outer(w, c, x))


def weighted_congruence(w: np.ndarray, c: np.ndarray, d: np.ndarray) -> np.ndarray:
    """sum_k w_k C_k diag(d) C_k^T, (3, 3), column by column as matrix products."""
    out = np.zeros((3, 3))
    for a in range(3):
        col = c[:, :, a]
        out += d[a] * ((col * w[:, None]).T @ col)
    return out


def _bin_sums(bin_of: np.ndarray, block_of: np.ndarray, c: np.ndarray, w: np.ndarray,
              m: int) -> np.ndarray:
    """sum_k w_k C[block_of[k]] over the increments of each bin, (m, 3, 3): both partitions
    are runs of consecutive increments, so the sums go over their (few) common pieces."""
    change = np.concatenate([[True], (np.diff(bin_of) != 0) | (np.diff(block_of) != 0)])
    piece = np.cumsum(change) - 1
    first = np.nonzero(change)[0]
    wp = np.bincount(piece, weights=w)
    cw = c[block_of[first]].reshape(-1, 9) * wp[:, None]
    return np.array([np.bincount(bin_of[first], weights=cw[:, i], minlength=m)
                     for i in range(9)]).T.reshape(-1, 3, 3)


def _window_weight_vector(n: int, s_loc: np.ndarray, e_loc: np.ndarray, w_s: np.ndarray,
                          w_e: np.ndarray) -> np.ndarray:
    """W_k: weight of increment k in (end-window average - start-window average) of the
    attitude error, i.e. end weights at or after k minus start weights at or after k."""
    fw_s = np.zeros(n)
    fw_s[s_loc] = w_s
    fw_e = np.zeros(n)
    fw_e[e_loc] = w_e
    return np.cumsum(fw_e[::-1])[::-1] - np.cumsum(fw_s[::-1])[::-1]


def data_sensitivity(
    ts: TrajectorySums, u: np.ndarray, h: np.ndarray, g: float, bias_from_start: bool,
    g_sensitivity: bool = False, phi: np.ndarray | None = None,
    accel: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """d(measurement vector)/d(parameters), shape (4, 24), about the actual motion (4, 33)
    with g_sensitivity: the 9 gyro g-sensitivities after the 24, eq. [15].

    The same first-order model as eqs. [3]-[5], but evaluated on the measured trajectory
    instead of the nominal one: a residual gyro error E acting on increment k tilts the
    analytic platform by C_k E dtheta_k from then on (phi = sum C_k E dtheta_k, eq. [3] in
    sampled form, earth rate and the actual rotation angles and tilts included, and less
    what the start-window gyro-bias estimate absorbs); a residual accelerometer error L
    changes each window average by sum w_k C_k L f_k (eq. [4]). With nominal motion this
    reproduces `model.sequence_sensitivity`; with real fixture errors it stays exact to
    first order, which is what lets the iteration converge to the micro-radian level.
    A residual g-sensitivity G acts on increment k as G dv_k, less what the start-window
    bias absorbs (G times that window's mean specific force), eq. [15].
    phi, accel : `attitude_sensitivity` and `accel_window_sensitivity` when already known.
    """
    if phi is None:
        phi = attitude_sensitivity(ts, bias_from_start, g_sensitivity)
    da_s, da_e = accel if accel is not None else accel_window_sensitivity(ts)
    proj = h @ (np.eye(3) - np.outer(u, u))  # (2, 3): horizontal components
    gux = g * (h @ skew(u))  # (2, 3): g u x phi, horizontal components
    out = np.zeros((4, phi.shape[1]))
    out[:2] = gux @ phi
    out[:2, :N_PARAMS] += proj @ (da_e - da_s)
    out[2, :N_PARAMS] += u @ da_s
    out[3, :N_PARAMS] += u @ da_e
    return out


def _unit_errors() -> tuple[ErrorMatrices, ...]:
    return tuple(ErrorMatrices.from_vector(np.eye(N_PARAMS)[j]) for j in range(N_PARAMS))


#: The error matrices of each of the 24 parameters at unit value, PARAM_NAMES order.
UNIT_ERRORS: tuple[ErrorMatrices, ...] = _unit_errors()


def accel_window_sensitivity(ts: TrajectorySums) -> tuple[np.ndarray, np.ndarray]:
    """(da_s, da_e), each (3, 24): the change of the start and end window averages of the
    specific force in B_Strt per unit of each parameter, eq. [4] about the actual motion
    (window averages of C_k L f_k, of C_k diag(asym) |f_k| and of C_k l_bias); zero for
    the gyro parameters."""
    c = ts.c
    vs, vsa, vsb = outer_sum(c, ts.s_f), diag_sum(c, ts.s_af), weighted_sum(ts.s_1, c)
    ve, vea, veb = outer_sum(c, ts.e_f), diag_sum(c, ts.e_af), weighted_sum(ts.e_1, c)
    da_s, da_e = np.zeros((3, N_PARAMS)), np.zeros((3, N_PARAMS))
    for j, (name, em) in enumerate(zip(PARAM_NAMES, UNIT_ERRORS, strict=True)):
        if name in ("lx", "ly", "lz"):
            da_s[:, j], da_e[:, j] = vsb @ em.l_bias, veb @ em.l_bias
        elif name[0] == "l" and len(name) == 4:
            asym = np.diag(em.l_asym)
            da_s[:, j], da_e[:, j] = vsa @ asym, vea @ asym
        elif name[0] in "lm":
            e = em.l_lin + em.l_mis
            da_s[:, j] = np.einsum("ab,iab->i", e, vs)
            da_e[:, j] = np.einsum("ab,iab->i", e, ve)
    return da_s, da_e


def attitude_sensitivity(ts: TrajectorySums, bias_from_start: bool,
                         g_sensitivity: bool = False) -> np.ndarray:
    """d(phi)/d(parameters), shape (3, 24) or (3, 33): the end-minus-start window average
    of the attitude error in B_Strt per unit of each gyro parameter (eq. [3] in sampled
    form, less what the start-window bias absorbs; eq. [15] for G). Accelerometer columns
    are zero."""
    c = ts.c
    # Gyro: phi for E[a, b] = 1 is sum_k W_k C_k[:, a] dtheta_k[b] (less the bias leverage).
    tg = outer_sum(c, ts.w_dth)
    tga = diag_sum(c, ts.w_adth)
    p = weighted_sum(ts.wdt, c)
    if bias_from_start:
        tg = tg - np.einsum("ia,b->iab", p, ts.s_sum)
        tga = tga - p * ts.s_abs[None, :]
    out = np.zeros((3, len(ALL_NAMES) if g_sensitivity else N_PARAMS))
    if g_sensitivity:  # eq. [15]: phi for G[a, b] = 1 is sum_k W_k C_k[:, a] dv_k[b]
        tgs = outer_sum(c, ts.w_dv)
        if bias_from_start:
            tgs = tgs - np.einsum("ia,b->iab", p, ts.s_fmean)
        out[:, N_PARAMS:] = tgs.reshape(3, 9)
    for j, (name, em) in enumerate(zip(PARAM_NAMES, UNIT_ERRORS, strict=True)):
        if name[0] not in "kn":
            continue
        if name[0] == "k" and len(name) == 4:
            out[:, j] = tga @ np.diag(em.k_asym)
        else:
            out[:, j] = np.einsum("ab,iab->i", em.k_lin + em.k_mis, tg)
    return out


def gyro_row_sensitivity(phi: np.ndarray, c_e_mean: np.ndarray, w_ie: np.ndarray,
                         df: np.ndarray, d_abs: np.ndarray | None = None) -> np.ndarray:
    """d(z)/d(parameters), shape (3, n) for phi (3, n): how the gyro rows z = end-window
    mean rate - start-window bias - C_End^T w_IE (all in B) see the residual errors.

    A gyro error E (and asymmetry A) acts on the earth rate the unit senses at rest in each
    window: E (w_End - w_Strt) + A d_abs, w_End = C_End^T w_IE and d_abs (3,) the end
    minus start window mean of |rate| the asymmetry compensation sees (default
    |w_End| - |w_Strt|); a g-
    sensitivity G adds G (f_End - f_Strt) = G df (eq. [17]); and the attitude error phi
    the errors leave by the end window (the computed C_B^BStrt is (I + (phi x)) times the
    true one) turns the earth rate the processing removes there: C_End^T (phi x w_IE).
    """
    n = phi.shape[1]
    w_s = np.asarray(w_ie, dtype=float)
    w_e = c_e_mean.T @ w_s
    out = -c_e_mean.T @ skew(w_s) @ phi
    for j, (name, em) in enumerate(zip(PARAM_NAMES, UNIT_ERRORS, strict=True)):
        if name[0] not in "kn":
            continue
        out[:, j] += ((em.k_lin + em.k_mis) @ (w_e - w_s)
                      + np.diag(em.k_asym) * (np.abs(w_e) - np.abs(w_s) if d_abs is None
                                              else d_abs))
    if n > N_PARAMS:
        out[:, N_PARAMS:] += np.kron(np.eye(3), np.asarray(df)[None, :])
    return out


def heading_sensitivity(
    ts: TrajectorySums, u: np.ndarray, h: np.ndarray, g: float, w_ie: np.ndarray,
    bias_from_start: bool,
) -> np.ndarray:
    """d(measurement vector)/d(azimuth error of C_NED^BStrt), shape (4,), m/s^2 per rad.

    An azimuth error psi leaves an earth-rate error dw = psi (u x w_ie), constant in the
    start frame, in eq. [2]. When the start window's gyro average sets the bias, that
    absorbs dw in the start orientation only, so the platform drifts at (I - C(t)) dw;
    otherwise at dw. The measurement sees g u x (end minus start average of the drift).
    """
    phi = heading_attitude(ts, u, w_ie, bias_from_start)
    return np.concatenate([g * (h @ np.cross(u, phi)), [0.0, 0.0]])


def levelling_sensitivity(
    da_s: np.ndarray, ts: TrajectorySums, u: np.ndarray, h: np.ndarray, g: float,
    w_ie: np.ndarray, c_e_mean: np.ndarray, bias_from_start: bool, n: int,
) -> tuple[np.ndarray, np.ndarray]:
    """What the accelerometer errors do through the levelling, shapes (4, n) and (3, n).

    da_s : (3, 24) the start window's specific-force change per parameter
    (`accel_window_sensitivity`). The start window's specific force levels the earth-rate
    frame: an accelerometer error da there turns down by du = -(I - u u^T) da / g, i.e. the
    frame by u x du, and the earth rate the processing removes by dw = (u x du) x w_IE.
    That acts on the platform and on the gyro rows like an azimuth error
    (`heading_sensitivity`), about a horizontal axis instead of down.
    """
    lever = np.sum(ts.wdt) * np.eye(3)
    if bias_from_start:
        lever = lever - weighted_sum(ts.wdt, ts.c)
    du = -((np.eye(3) - np.outer(u, u)) @ da_s) / g  # (3, 24)
    dw = np.cross(np.cross(u, du.T), w_ie)  # (24, 3): the removed earth rate is off by +dw
    phi = dw @ lever.T  # (24, 3)
    out_v, out_z = np.zeros((4, n)), np.zeros((3, n))
    # Opposite to an azimuth correction that changes the removed rate by +dw.
    out_v[:2, :N_PARAMS] = -g * (h @ np.cross(u, phi).T)
    out_z[:, :N_PARAMS] = -((c_e_mean.T - np.eye(3)) @ dw.T
                            + c_e_mean.T @ np.cross(phi, w_ie).T)
    return out_v, out_z


def heading_attitude(ts: TrajectorySums, u: np.ndarray, w_ie: np.ndarray,
                     bias_from_start: bool) -> np.ndarray:
    """The end-minus-start window average of the attitude error, (3,) rad, per rad of
    azimuth error (see `heading_sensitivity`)."""
    dw = np.cross(u, w_ie)
    lever = np.sum(ts.wdt) * np.eye(3)
    if bias_from_start:
        lever = lever - weighted_sum(ts.wdt, ts.c)
    return lever @ dw
