"""Gyro-bias drift over a sequence, modelled from both stationary windows
(docs/srt-math-extensions.md eqs. [18]-[20]).

The gyro bias b(t) of a sequence is a random walk of intensity q (rad^2/s^3 per axis, the
short-time form of a Gauss-Markov bias) about its start window's average. The gyro data
of both windows see it: their averages differ by the change Db (which the solver finds
with the parameters, from the end window's gyro average), and within each window the rate
follows b(t) about its average (earth rate and g-sensitivity are constant there). Given
those, the random walk's conditional mean over the whole sequence is

    b(t) - <b>_start = mu(t) Db + s0(t)                                              [18]

with mu(t) going from 0 in the start window to 1 in the end window (a ramp across the
rotations, between the window edges when the windows see the drift well, between the
window centres when they do not) and s0(t) the shape the windows' own rates show; its
conditional covariance P enters the measurement covariance through the attitude it leaves,
eq. [19]. `drift_intensity` estimates q from what the run's gyro rows show of the bias
changes, eq. [20]. Everything is evaluated on a grid of at most DRIFT_BINS time bins.
Pure functions on arrays.
"""

from __future__ import annotations

from collections.abc import Sequence as SeqType
from dataclasses import dataclass

import numpy as np

from station.srt.rotation import skew

#: Time bins of a window, and at most for the time between the windows.
WINDOW_BINS = 10
GAP_BINS = 80
#: Floor on the variance of a window bin's mean rate, (rad/s)^2: keeps noise-free data
#: from making the conditioning singular.
RATE_FLOOR_VAR = (2e-10) ** 2


@dataclass(frozen=True)
class DriftGrid:
    """The time bins of one sequence for the drift model.

    bin_of : (N,) the bin of each increment.  t : (M,) bin centre times, s.  ws, we : (M,)
    the window averaging weights per bin (each sums to 1).  start, end : (M,) bool, the
    bins of the two windows.  dev : (M, 3) rad/s, a window bin's mean rate less its window's
    average (zero outside the windows).  count : (M,) increments per bin.  rate_var :
    (3,) the white-noise variance of one increment's rate, (rad/s)^2.
    """

    bin_of: np.ndarray
    t: np.ndarray
    ws: np.ndarray
    we: np.ndarray
    start: np.ndarray
    end: np.ndarray
    dev: np.ndarray
    count: np.ndarray
    rate_var: np.ndarray

    def per_increment(self, values: np.ndarray) -> np.ndarray:
        """Bin values (M, 3) spread to the increments, (N, 3)."""
        return np.repeat(values, self.count.astype(int), axis=0)

    @classmethod
    def build(cls, t_mid: np.ndarray, dt: np.ndarray, dtheta: np.ndarray, n_s: int, n_e: int,
              w_s: np.ndarray, w_e: np.ndarray, rate_var: np.ndarray) -> DriftGrid:
        """From the middle times t_mid (N,) and intervals dt (N,) of a sequence's increments,
        its angle increments dtheta (N, 3) (compensated), the first n_s and last n_e
        increments being the windows with averaging weights w_s, w_e."""
        n = t_mid.size
        edges = np.concatenate([
            np.linspace(0, n_s, min(WINDOW_BINS, n_s) + 1)[:-1],
            np.linspace(n_s, n - n_e, max(1, min(GAP_BINS, n - n_e - n_s)) + 1)[:-1],
            np.linspace(n - n_e, n, min(WINDOW_BINS, n_e) + 1),
        ])
        edges = np.unique(np.round(edges).astype(int))
        bin_of = np.searchsorted(edges, np.arange(n), side="right") - 1
        m = edges.size - 1
        count = np.bincount(bin_of, minlength=m).astype(float)
        t = np.bincount(bin_of, weights=t_mid, minlength=m) / count
        ws = np.zeros(m)
        np.add.at(ws, bin_of[:n_s], w_s)
        we = np.zeros(m)
        np.add.at(we, bin_of[n - n_e:], w_e)
        start, end = ws > 0, we > 0
        rate = dtheta / dt[:, None]
        dev = np.zeros((m, 3))
        for mask, sl in ((start, slice(0, n_s)), (end, slice(n - n_e, n))):
            mean = rate[sl].mean(axis=0)
            sums = np.array([np.bincount(bin_of[sl], weights=rate[sl, a] - mean[a],
                                         minlength=m) for a in range(3)]).T
            dev[mask] = sums[mask] / count[mask, None]
        return cls(bin_of, t, ws / ws.sum(), we / we.sum(), start, end, dev, count,
                   np.asarray(rate_var, dtype=float))


@dataclass(frozen=True)
class DriftShape:
    """The conditional mean and covariance of the bias over a sequence, eq. [18].

    mu : (M, 3) the bias change's profile per axis.  s0 : (M, 3) rad/s, the shape the
    windows show.  The conditional covariance of what remains on axis a is
    prior - gain[a] @ hc, (M, M) (rad/s)^2, kept as its factors.
    """

    mu: np.ndarray
    s0: np.ndarray
    prior: np.ndarray  # (M, M) covariance of b - <b>_start
    gain: np.ndarray  # (3, M, n_obs)
    hc: np.ndarray  # (n_obs, M)


def drift_shape(grid: DriftGrid, q: float) -> DriftShape:
    """Condition a random walk of intensity q (rad^2/s^3) on the windows' data, eq. [18].

    d = b - <b>_start has covariance (I - 1 w_s^T) K (I - 1 w_s^T)^T, K = q min(t_j, t_l);
    it is seen through w_e^T d = Db (exactly: the solver carries Db's own uncertainty)
    and through each window bin's deviation from its window's average (with the white
    noise of a bin's mean rate).
    """
    m = grid.t.size
    tau = grid.t - grid.t[0]
    k = max(q, 1e-300) * np.minimum.outer(tau, tau)
    kw = k @ grid.ws  # (I - 1 w^T) K (I - 1 w^T)^T from outer products
    cd = k - kw[None, :] - kw[:, None] + float(grid.ws @ kw)
    s_idx, e_idx = np.nonzero(grid.start)[0], np.nonzero(grid.end)[0]
    h = np.zeros((1 + s_idx.size + e_idx.size, m))
    h[0] = grid.we
    h[1 + np.arange(s_idx.size), s_idx] = 1.0
    rows = 1 + s_idx.size + np.arange(e_idx.size)
    h[rows] = -grid.we
    h[rows, e_idx] += 1.0
    hc = h @ cd
    hch = hc @ h.T
    mu = np.zeros((m, 3))
    s0 = np.zeros((m, 3))
    gains = np.zeros((3, m, h.shape[0]))
    for a in range(3):
        noise = np.concatenate([[RATE_FLOOR_VAR],
                                grid.rate_var[a] / grid.count[s_idx] + RATE_FLOOR_VAR,
                                grid.rate_var[a] / grid.count[e_idx] + RATE_FLOOR_VAR])
        gain = np.linalg.solve(hch + np.diag(noise), hc).T  # (M, n_obs) = C_d H^T S^-1
        mu[:, a] = gain[:, 0]
        obs = np.concatenate([grid.dev[s_idx, a], grid.dev[e_idx, a]])
        s0[:, a] = gain[:, 1:] @ obs
        gains[a] = gain
    return DriftShape(mu, s0, cd, gains, hc)


def drift_terms(shape: DriftShape, a: np.ndarray, u: np.ndarray, h: np.ndarray, g: float,
                c_e_mean: np.ndarray, w_ie: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(j_db (4, 3), z_db (3, 3), drift_cov (4, 4)) of one sequence, eqs. [18]-[19].

    a : (M, 3, 3) the sum of W_k C_k dt_k over each bin (W_k the weight of increment k in
    the end-minus-start window average of the attitude error). j_db : the measurement
    vector's sensitivity to the bias change, g u x sum_j A_j mu_j. z_db : the gyro rows'
    (identity, less the earth rate the attitude error turns). drift_cov : the covariance of
    the measurement vector from what the drift model leaves, sum over the bias axes of
    X_a^T P_a X_a, X_a the a-th columns of the A_j.
    """
    j_phi = np.vstack([g * (h @ skew(u)), np.zeros((2, 3))])
    lever = np.einsum("jk,jik->ik", shape.mu, a)  # column k: bias axis k
    j_db = j_phi @ lever
    z_db = np.eye(3) - c_e_mean.T @ skew(w_ie) @ lever
    cov_phi = np.zeros((3, 3))
    for i in range(3):  # X^T (prior - gain hc) X without forming the (M, M) posterior
        x = a[:, :, i]
        cov_phi += x.T @ (shape.prior @ x) - (x.T @ shape.gain[i]) @ (shape.hc @ x)
    return j_db, z_db, j_phi @ cov_phi @ j_phi.T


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
