"""Measurements of one sequence from its IMU data, equation [1] (SRT-MATH.md section 4).

From the (compensated) increments of one sequence this module finds the start and end
windows, levels the earth-rate frame with the start window's own accelerometer average,
estimates the sequence's gyro bias from the start window, integrates the attitude (eq. [2]),
averages the specific force over both windows in the start frame (the analytic platform),
and forms dA_H and the two down measurements with their noise covariance.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from station.srt.attitude import Attitude
from station.srt.earth import Site
from station.srt.model import horizontal_axes
from station.srt.params import N_PARAMS, PARAM_NAMES, ErrorMatrices
from station.srt.rotation import axis_angle, skew
from station.srt.sequences import Sequence

Averaging = Literal["mean", "average_of_averages"]
DownForm = Literal["norm", "projection"]
GyroBiasMode = Literal["start_window", "none"]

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
        window (gyro average minus earth rate in the levelled frame); "none" trusts the
        compensation coefficients.
    level : level the earth-rate frame C_NED^BStrt with the start window's specific force.
    coning : add the two-sample coning correction to the angle increments.
    heading_sigma_rad : uncertainty of the azimuth of the earth-rate frame C_NED^BStrt
        (fixture heading, IMU mounting, axis angle errors; levelling removes only the
        tilt). Its effect on each sequence is added to the measurement covariance, which
        is the same as estimating a per-sequence azimuth error with that prior.
    heading : "sequence" estimates and removes that azimuth error here, sequence by
        sequence; "solver" leaves it to the solver, which shares one azimuth among the
        sequences that start in the same orientation (`SequenceMeasurement.heading_z`).
    """

    averaging: Averaging = "mean"
    down_form: DownForm = "norm"
    gyro_bias: GyroBiasMode = "start_window"
    level: bool = True
    coning: bool = False
    heading_sigma_rad: float = 3e-3
    heading: Literal["sequence", "solver"] = "sequence"


@dataclass(frozen=True)
class NoiseModel:
    """What a sequence's first measurement learned about its noise and sensitivity, reused
    by later passes of the iteration (they change only at second order between passes).

    cov : (4, 4) measurement covariance before the azimuth term.  h : (4, 24) sensitivity.
    j_psi : (4,) effect of an azimuth error.  j_z : (3,) its effect on the end-window gyro
    average, var_z : (3,) that average's noise variance.  sig_gyro, sig_accel : (3,)
    per-sample noise std (rad, m/s).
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


@dataclass(frozen=True)
class SequenceMeasurement:
    """Measurements of one sequence (eq. [1]) with their quality and noise.

    dA_H : (3,) m/s^2 along B_Strt x, y, z.  down_start, down_end : m/s^2.
    vector : (4,) the solver's measurement vector (dA_H along the two horizontal axes,
        down_start, down_end).  cov : (4, 4) its noise covariance, (m/s^2)^2.
    u_down : (3,) nominal down in B_Strt.  gyro_bias : (3,) rad/s, estimated from the start
        window (in the compensated frame; zero when not estimated).
    c_end : (3, 3) C_BEnd^BStrt from the gyros.
    h : (4, 24) the model of eqs. [3]-[5] linearised about this sequence's actual motion
        (`data_sensitivity`).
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


def _earth_rate_bstrt(seq: Sequence, site: Site, a_s_body: np.ndarray,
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
    w_ie = _earth_rate_bstrt(seq, site, a_s_body, options)  # w_IE^BStrt, eq. [2]
    if azimuth_rad:
        w_ie = axis_angle(u_meas if options.level else u_nom, azimuth_rad) @ w_ie
    bias_from_start = options.gyro_bias == "start_window"
    start_bias = dth[s_loc].sum(axis=0) / t_s - w_ie  # what the start window shows
    bias = start_bias if bias_from_start else np.zeros(3)
    dth_c = dth - np.outer(dt_all, bias)

    # Attitude, eq. [2], and the specific force of both windows in the start frame.
    att = Attitude(dth_c, tt, t_start, w_ie, coning=options.coning)
    c_s = att.matrices_at_middles(s_loc)  # C_B^BStrt where the windows are
    c_e = att.matrices_at_middles(e_loc)
    c_end_att = att.matrix_at_end(int(e_loc[0]))  # C_BEnd^BStrt at the end window start
    w_s = window_weights(s_loc.size, options.averaging)
    w_e = window_weights(e_loc.size, options.averaging)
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
    dt_mean = float(np.mean(dt_all))

    if reuse is not None and reuse.noise is not None:
        nm = reuse.noise
    else:
        if known_noise is None:  # from the windows' own scatter
            sig_g = np.sqrt(0.5 * (_noise_std(dth_c[s_loc]) ** 2 + _noise_std(dth_c[e_loc]) ** 2))
            sig_a = np.sqrt(0.5 * (_noise_std(dvv[s_loc]) ** 2 + _noise_std(dvv[e_loc]) ** 2))
        else:
            sig_g, sig_a = (np.broadcast_to(np.asarray(x, dtype=float), (3,)) for x in known_noise)
        block = max(1, int(SUM_BLOCK_S / dt_mean))
        ts = TrajectorySums.build(att, dth_c, dvv / dt_all[:, None], s_loc, e_loc, w_s, w_e,
                                  dt_all, block)
        cov = noise_covariance(ts, sig_g, sig_a / dt_mean, u, h, g, bias_from_start)
        cov = cov + np.eye(4) * model_floor_mps2**2
        var_z = sig_g**2 * (1.0 / s_loc.size + 1.0 / e_loc.size) / dt_mean**2
        nm = NoiseModel(
            cov=cov,
            h=data_sensitivity(ts, u, h, g, bias_from_start),
            j_psi=heading_sensitivity(ts, u, h, g, w_ie, bias_from_start),
            j_z=(c_e.mean(axis=0).T - np.eye(3)) @ np.cross(u, w_ie),
            var_z=var_z + HEADING_RATE_FLOOR_RADPS**2,
            sig_gyro=np.asarray(sig_g), sig_accel=np.asarray(sig_a),
            s_idx=s_idx, e_idx=e_idx,
        )

    # Azimuth of the earth-rate frame (levelling fixes only its tilt): estimated from the
    # end window's gyro average where the rotation makes it visible, else its prior.
    psi, var_psi = 0.0, options.heading_sigma_rad**2
    z = np.zeros(3)
    if options.gyro_bias != "none" and var_psi > 0:
        # The end window's rate less the start window's bias shows the earth-rate error.
        w_end = dth[e_loc].sum(axis=0) / float(np.sum(dt_all[e_loc])) - start_bias
        z = w_end - c_e.mean(axis=0).T @ w_ie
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
    }
    return SequenceMeasurement(
        key=key, sequence_id=seq.id, dA_H=dA_H, down_start=down_s, down_end=down_e,
        vector=vector, cov=cov, u_down=u_model, gyro_bias=bias, c_end=c_end_att,
        h=nm.h, quality=quality, noise=nm, heading_z=z,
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
    ) -> TrajectorySums:
        """From the sequence's attitude, its increments dtheta (N, 3),
        specific force f (N, 3), the window indices and weights and dt (N,)."""
        n = dtheta.shape[0]
        big_w = _window_weight_vector(n, s_loc, e_loc, w_s, w_e)
        m = -(-n // block)
        bins = np.arange(n) // block

        def binsum(rows: list[np.ndarray], at: np.ndarray | None = None) -> np.ndarray:
            where = bins if at is None else bins[at]
            return np.array([np.bincount(where, weights=r, minlength=m) for r in rows])

        abs_dth = np.abs(dtheta)
        full = binsum([big_w, big_w**2, big_w * dt,
                       *(big_w * dtheta.T), *(big_w * abs_dth.T)])
        fs, fas = f[s_loc].T, np.abs(f[s_loc]).T
        start = binsum([big_w[s_loc], w_s**2, *(w_s * fs), *(w_s * fas), w_s], s_loc)
        fe, fae = f[e_loc].T, np.abs(f[e_loc]).T
        end = binsum([w_e**2, *(w_e * fe), *(w_e * fae), w_e], e_loc)
        centre = np.minimum(np.arange(m) * block + block // 2, n - 1)
        t_s = float(np.sum(dt[s_loc]))
        return cls(
            c=att.matrices_at_middles(centre),
            w=full[0], w2=full[1], wdt=full[2], w_dth=full[3:6].T, w_adth=full[6:9].T,
            w_in_s=start[0], s2=start[1], s_f=start[2:5].T, s_af=start[5:8].T, s_1=start[8],
            e2=end[0], e_f=end[1:4].T, e_af=end[4:7].T, e_1=end[7],
            t_s=t_s, n_s=int(s_loc.size),
            s_sum=dtheta[s_loc].sum(axis=0) / t_s, s_abs=abs_dth[s_loc].sum(axis=0) / t_s,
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
    ts: TrajectorySums, u: np.ndarray, h: np.ndarray, g: float, bias_from_start: bool
) -> np.ndarray:
    """d(measurement vector)/d(parameters), shape (4, 24), about the actual motion.

    The same first-order model as eqs. [3]-[5], but evaluated on the measured trajectory
    instead of the nominal one: a residual gyro error E acting on increment k tilts the
    analytic platform by C_k E dtheta_k from then on (phi = sum C_k E dtheta_k, eq. [3] in
    sampled form, earth rate and the actual rotation angles and tilts included, and less
    what the start-window gyro-bias estimate absorbs); a residual accelerometer error L
    changes each window average by sum w_k C_k L f_k (eq. [4]). With nominal motion this
    reproduces `model.sequence_sensitivity`; with real fixture errors it stays exact to
    first order, which is what lets the iteration converge to the micro-radian level.
    """
    c = ts.c
    # Gyro: phi for E[a, b] = 1 is sum_k W_k C_k[:, a] dtheta_k[b] (less the bias leverage).
    tg = outer_sum(c, ts.w_dth)
    tga = diag_sum(c, ts.w_adth)
    if bias_from_start:
        p = weighted_sum(ts.wdt, c)
        tg = tg - np.einsum("ia,b->iab", p, ts.s_sum)
        tga = tga - p * ts.s_abs[None, :]
    # Accelerometer: window averages of C_k[:, a] f_k[b] (and |f|, and 1 for the bias).
    vs, vsa, vsb = outer_sum(c, ts.s_f), diag_sum(c, ts.s_af), weighted_sum(ts.s_1, c)
    ve, vea, veb = outer_sum(c, ts.e_f), diag_sum(c, ts.e_af), weighted_sum(ts.e_1, c)

    proj = h @ (np.eye(3) - np.outer(u, u))  # (2, 3): horizontal components
    gux = g * (h @ skew(u))  # (2, 3): g u x phi, horizontal components
    out = np.zeros((4, N_PARAMS))

    def gyro_col(e: np.ndarray, asym: np.ndarray | None = None) -> np.ndarray:
        phi = np.einsum("ab,iab->i", e, tg) if asym is None else tga @ asym
        return np.concatenate([gux @ phi, [0.0, 0.0]])

    def accel_col(e: np.ndarray | None = None, asym: np.ndarray | None = None,
                  bias: np.ndarray | None = None) -> np.ndarray:
        if e is not None:
            da_s, da_e = np.einsum("ab,iab->i", e, vs), np.einsum("ab,iab->i", e, ve)
        elif asym is not None:
            da_s, da_e = vsa @ asym, vea @ asym
        else:
            da_s, da_e = vsb @ bias, veb @ bias
        return np.concatenate([proj @ (da_e - da_s), [u @ da_s, u @ da_e]])

    for j, name in enumerate(PARAM_NAMES):
        unit = np.zeros(N_PARAMS)
        unit[j] = 1.0
        em = ErrorMatrices.from_vector(unit)
        if name[0] == "k":
            out[:, j] = (gyro_col(em.k_lin) if len(name) == 3
                         else gyro_col(em.k_lin, np.diag(em.k_asym)))
        elif name[0] == "n":
            out[:, j] = gyro_col(em.k_mis)
        elif name in ("lx", "ly", "lz"):
            out[:, j] = accel_col(bias=em.l_bias)
        elif name[0] == "l" and len(name) == 4:
            out[:, j] = accel_col(asym=np.diag(em.l_asym))
        else:
            out[:, j] = accel_col(e=em.l_lin + em.l_mis)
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
    dw = np.cross(u, w_ie)
    lever = np.sum(ts.wdt) * np.eye(3)
    if bias_from_start:
        lever = lever - weighted_sum(ts.wdt, ts.c)
    phi = lever @ dw
    return np.concatenate([g * (h @ np.cross(u, phi)), [0.0, 0.0]])
