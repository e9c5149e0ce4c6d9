"""The noise and sensitivity of one sequence's measurements about its measured motion.

docs/srt-math.md section 11: the first-order model of eqs. [3]-[5] evaluated on the
trajectory the gyros measured (11.1, `data_sensitivity`), the effect of an azimuth error
of the earth-rate frame (11.2, `heading_sensitivity`), the white-noise covariance of the
measurement vector (11.4, `noise_covariance`), and docs/srt-math-extensions.md: the
g-sensitivities (eq. [15]), the gyro rows (eq. [17]) and the drift bins (eq. [18]). All of
it is sums over the sequence of functions of the attitude, made once per block of a few
milliseconds (`TrajectorySums`). Pure mathematics: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from station.srt.attitude import Attitude
from station.srt.drift import DriftGrid
from station.srt.params import ALL_NAMES, GROUPS, INDEX, N_PARAMS, ErrorMatrices
from station.srt.rotation import skew

#: Length of the blocks over which the noise and sensitivity sums evaluate the attitude, s.
SUM_BLOCK_S = 0.004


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
        big_w = window_weight_vector(n, s_loc, e_loc, w_s, w_e)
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


def bin_sums(bin_of: np.ndarray, block_of: np.ndarray, c: np.ndarray, w: np.ndarray,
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


def window_weight_vector(n: int, s_loc: np.ndarray, e_loc: np.ndarray, w_s: np.ndarray,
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


def _columns(*keys: str) -> tuple[tuple[int, ErrorMatrices], ...]:
    """(column, error matrices at unit value) of the parameters of the `params.GROUPS`
    with these keys (eqs. [6]-[11])."""
    unknown = set(keys) - {g.key for g in GROUPS}
    if unknown:
        raise ValueError(f"no parameter group {sorted(unknown)} in params.GROUPS")
    return tuple((INDEX[n], UNIT_ERRORS[INDEX[n]])
                 for g in GROUPS if g.key in keys for n in g.names)


#: The gyro parameters that act through K = k_lin + k_mis, and the asymmetries [6], [10].
GYRO_LINEAR = _columns("gyro_scale", "gyro_orth")
GYRO_ASYM = _columns("gyro_asym")
#: The accelerometer parameters that act through L = l_lin + l_mis, the asymmetries and
#: the biases [7], [11].
ACCEL_LINEAR = _columns("accel_scale", "accel_mis")
ACCEL_ASYM = _columns("accel_asym")
ACCEL_BIAS = _columns("accel_bias")


def accel_window_sensitivity(ts: TrajectorySums) -> tuple[np.ndarray, np.ndarray]:
    """(da_s, da_e), each (3, 24): the change of the start and end window averages of the
    specific force in B_Strt per unit of each parameter, eq. [4] about the actual motion
    (window averages of C_k L f_k, of C_k diag(asym) |f_k| and of C_k l_bias); zero for
    the gyro parameters."""
    c = ts.c
    vs, vsa, vsb = outer_sum(c, ts.s_f), diag_sum(c, ts.s_af), weighted_sum(ts.s_1, c)
    ve, vea, veb = outer_sum(c, ts.e_f), diag_sum(c, ts.e_af), weighted_sum(ts.e_1, c)
    da_s, da_e = np.zeros((3, N_PARAMS)), np.zeros((3, N_PARAMS))
    for j, em in ACCEL_BIAS:
        da_s[:, j], da_e[:, j] = vsb @ em.l_bias, veb @ em.l_bias
    for j, em in ACCEL_ASYM:
        asym = np.diag(em.l_asym)
        da_s[:, j], da_e[:, j] = vsa @ asym, vea @ asym
    for j, em in ACCEL_LINEAR:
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
    for j, em in GYRO_ASYM:
        out[:, j] = tga @ np.diag(em.k_asym)
    for j, em in GYRO_LINEAR:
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
    for j, em in GYRO_LINEAR + GYRO_ASYM:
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
