"""The effect of an unmodelled gyro bias on a sequence, equations [12]-[14].

docs/srt-math.md section 7.

General form: the attitude error at time t is the integral of C_B^BStrt(tau) K_Bias dtau
from t_SeqStrt, and the measurement error is g u_Dwn x (end-window average minus
start-window average of that attitude error). `SequenceTiming` describes the time line of a
sequence (rates, dwells, windows); for constant-rate rotations and no dwell the result is the
closed form of eqs. [12]-[13].
"""

from __future__ import annotations

from collections.abc import Sequence as SeqType
from dataclasses import dataclass

import numpy as np

from station.srt.rotation import axis_angle, skew
from station.srt.sequences import Sequence

#: F_Meas of eq. [14] for a plain mean or an average of averages.
F_MEAS = 0.5


@dataclass(frozen=True)
class SequenceTiming:
    """Time line of a sequence for the gyro-bias analysis.

    rates_rps : rotation rate magnitude of each rotation, rad/s, shape (n,) (> 0).
    dwells_s : stationary time after each rotation before the next one (or before the end
        window for the last), s, shape (n,). The settle time of a station.
    t_meas_s : length of the start and end averaging windows, s.
    f_meas : F_Meas of the averaging filter (eq. [14]), 1/2 for a mean.
    """

    rates_rps: tuple[float, ...]
    dwells_s: tuple[float, ...]
    t_meas_s: float
    f_meas: float = F_MEAS

    @classmethod
    def uniform(
        cls, seq: Sequence, rate_rps: float, t_meas_s: float, dwell_s: float = 0.0
    ) -> SequenceTiming:
        n = len(seq.rotations)
        return cls((rate_rps,) * n, (dwell_s,) * n, t_meas_s)


def rotation_integral(u: np.ndarray, theta: float, rate_rps: float) -> np.ndarray:
    """Integral of C_B^Bi,Strt over a constant-rate rotation, shape (3, 3), s (eq. [12]).

    T [I + ((1 - cos theta)/theta) (u x) + (1 - sin(theta)/theta) (u x)^2], T = |theta|/rate.
    """
    ux = skew(u)
    t_rot = abs(theta) / rate_rps
    return t_rot * (
        np.eye(3) + ((1.0 - np.cos(theta)) / theta) * ux + (1.0 - np.sin(theta) / theta) * (ux @ ux)
    )


def attitude_error_matrix(seq: Sequence, timing: SequenceTiming) -> np.ndarray:
    """M, shape (3, 3), s: the end-minus-start window average of the attitude error per unit
    gyro bias, so that dphi = M K_Bias (the braces of eq. [13], dwell included)."""
    n = len(seq.rotations)
    if len(timing.rates_rps) != n or len(timing.dwells_s) != n:
        raise ValueError(f"sequence {seq.id}: timing needs one rate and one dwell per rotation")
    frames = seq.rotation_frames()
    m = np.zeros((3, 3))
    for i, r in enumerate(seq.rotations):
        if timing.rates_rps[i] <= 0:
            raise ValueError(f"sequence {seq.id}: rotation {i + 1} rate must be positive")
        m += frames[i] @ rotation_integral(r.u, r.theta, timing.rates_rps[i])  # eq. [12]
        m += frames[i + 1] * timing.dwells_s[i]
    c_end = frames[-1]
    t = timing.t_meas_s
    # Start window: average error F T b; after it T b; end window adds F T C_End b.
    m += t * (np.eye(3) + timing.f_meas * (c_end - np.eye(3)))  # eq. [13]
    return m


def gyro_bias_effect(
    seq: Sequence,
    bias_radps: SeqType[float] | np.ndarray,
    timing: SequenceTiming,
    g: float = 9.80665,
    u_down: np.ndarray | None = None,
) -> np.ndarray:
    """e(dA_H)_GyroBias of eq. [13], shape (3,), m/s^2, components along B_Strt x, y, z."""
    u = seq.u_down_start() if u_down is None else np.asarray(u_down, dtype=float)
    b = np.asarray(bias_radps, dtype=float)
    return g * np.cross(u, attitude_error_matrix(seq, timing) @ b)


#: Gauss-Legendre nodes per quarter turn for the g-sensitivity integrals (exact to rounding
#: for the trigonometric integrands of a constant-rate turn).
_GL_PER_QUARTER = 12


def g_sensitivity_tensor(
    seq: Sequence, timing: SequenceTiming, g: float = 9.80665, u_down: np.ndarray | None = None
) -> np.ndarray:
    """T, shape (3, 3, 3), s m/s^2: the end-minus-start window average of the attitude error
    per unit g-sensitivity on the nominal motion, so that dphi = sum_ab G_ab T[:, a, b]
    (docs/srt-math-extensions.md eq. [17]).

    A gyro g-sensitivity G adds G f^B to the rate, f^B = -g C^T u_Dwn the specific force in
    B; the start window's bias estimate absorbs G f^B there, so the attitude error grows at
    -g C G (C^T - I) u_Dwn: nothing in the start window, over each turn the integral of
    that at constant rate, over each dwell its constant value, and F_Meas T_Meas of it in
    the end window (as eqs. [12]-[13] for a bias).
    """
    n = len(seq.rotations)
    if len(timing.rates_rps) != n or len(timing.dwells_s) != n:
        raise ValueError(f"sequence {seq.id}: timing needs one rate and one dwell per rotation")
    u = seq.u_down_start() if u_down is None else np.asarray(u_down, dtype=float)
    frames = seq.rotation_frames()

    def rate_error(c: np.ndarray) -> np.ndarray:
        # -g C[:, a] ((C^T - I) u)[b] for every (a, b): (..., 3, 3, 3)
        w = np.einsum("...ji,j->...i", c, u) - u
        return -g * np.einsum("...ia,...b->...iab", c, w)

    t = np.zeros((3, 3, 3))
    for i, r in enumerate(seq.rotations):
        rate = timing.rates_rps[i]
        if rate <= 0:
            raise ValueError(f"sequence {seq.id}: rotation {i + 1} rate must be positive")
        nodes = _GL_PER_QUARTER * max(1, int(np.ceil(abs(r.theta) / (np.pi / 2) - 1e-9)))
        x, wq = np.polynomial.legendre.leggauss(nodes)
        s = 0.5 * r.theta * (x + 1.0)  # turn angle at the nodes
        c = frames[i] @ axis_angle(np.tile(r.u, (nodes, 1)), s)
        t_rot = abs(r.theta) / rate
        t += 0.5 * t_rot * np.einsum("k,kiab->iab", wq, rate_error(c))
        t += timing.dwells_s[i] * rate_error(frames[i + 1])
    return t + timing.f_meas * timing.t_meas_s * rate_error(frames[-1])
