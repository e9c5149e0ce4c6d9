"""Gyro-bias drift over a sequence: the linear model between the two stationary windows and
what it leaves (docs/srt-math-extensions.md eqs. [18]-[20]).

The gyro bias of a sequence is estimated at its start window and modelled as changing
linearly, by a change Db found by the solver, to its end window (the end window is also
stationary, at a known attitude change, so its gyro average sees the change). A random-walk
bias of intensity q (rad^2/s^3 per axis, the short-time form of a Gauss-Markov bias) leaves
around that line a bridge-like residual whose attitude error `drift_model` propagates into
the measurement covariance per unit q; `drift_intensity` estimates q from the data's own
start-to-end bias changes over the run (an Allan-type two-sample variance at the sequence
time scale). Pure functions on arrays.
"""

from __future__ import annotations

from collections.abc import Sequence as SeqType
from typing import TYPE_CHECKING

import numpy as np

from station.srt.rotation import skew

if TYPE_CHECKING:
    from station.srt.measurements import TrajectorySums

#: Most time bins over which the drift residual's covariance is evaluated per sequence.
DRIFT_BINS = 200


def drift_model(ts: TrajectorySums, u: np.ndarray, h: np.ndarray, g: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """(j_db (4, 3), drift_cov (4, 4)) of one sequence.

    j_db : the measurement vector's sensitivity to a bias change Db (rad/s) applied as the
        ramp lambda(t) (0 at the start window's centre, 1 at the end window's), eq. [18]:
        phi = sum_k W_k C_k lambda_k dt_k Db, seen as g u x phi in dA_H.
    drift_cov : covariance of the measurement vector from a random-walk bias of unit
        intensity (1 rad^2/s^3 on each axis) less its start-window average and the ramp
        through the two window averages, eq. [19]; multiply by the intensity q.
    """
    c = ts.c
    j_phi = np.vstack([g * (h @ skew(u)), np.zeros((2, 3))])
    j_db = j_phi @ (ts.w_ldt @ c.reshape(-1, 9)).reshape(3, 3)
    m = c.shape[0]
    step = max(1, -(-m // DRIFT_BINS))
    at = np.arange(0, m, step)
    a = np.add.reduceat(ts.wdt[:, None, None] * c, at)  # (M, 3, 3) sum of W_k C_k dt_k
    ws = np.add.reduceat(ts.s_1, at)  # window averaging weights per bin (each sums to 1)
    we = np.add.reduceat(ts.e_1, at)
    tb = np.add.reduceat(ts.t, at) / np.add.reduceat(np.ones(m), at)
    t_sc, t_ec = float(ws @ tb) / float(ws.sum()), float(we @ tb) / float(we.sum())
    lam = (tb - t_sc) / (t_ec - t_sc)
    ws, we = ws / ws.sum(), we / we.sum()
    tau = tb - tb[0]
    k = np.minimum.outer(tau, tau)  # random walk of unit intensity from the first bin
    # r = b - (1 - lambda) <b>_start - lambda <b>_end, i.e. r = (I - S) b with S of rank 2
    # [19]: cov(r) = K - S K - K S^T + S K S^T, formed from outer products.
    u2 = np.column_stack([1.0 - lam, lam])  # S = u2 v2^T
    v2 = np.column_stack([ws, we])
    kv = k @ v2  # (M, 2)
    sk = u2 @ kv.T
    kr = k - sk - sk.T + u2 @ (v2.T @ kv) @ u2.T
    # sum_jl kr_jl A_j A_l^T, one column of the A_j at a time.
    cov_phi = sum(a[:, :, i].T @ kr @ a[:, :, i] for i in range(3))
    return j_db, j_phi @ cov_phi @ j_phi.T


def drift_intensity(z: SeqType[np.ndarray], var_z: SeqType[np.ndarray],
                    span_s: SeqType[float]) -> float:
    """Random-walk intensity q (rad^2/s^3, the same on every axis) from the gyro rows, eq. [20].

    z[i] : (3,) what sequence i's end window shows of the bias change after what the model
        explains (azimuth, g-sensitivity).  var_z[i] : (3,) the white-noise variance of
        that difference.  span_s[i] : time between the two window centres, s.
    E[z^2] = var_z + q span per axis, so q = sum(z^2 - var_z) / (3 sum span), at least 0.
    """
    num = sum(float(np.sum(np.asarray(zi) ** 2 - np.asarray(vi)))
              for zi, vi in zip(z, var_z, strict=True))
    den = 3.0 * float(np.sum(span_s))
    return max(0.0, num / den) if den > 0 else 0.0
