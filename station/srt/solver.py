"""Weighted least squares over all sequences (SRT-MATH.md section 6) with a residual check.

The stacked measurements y (4 per sequence) and the sensitivity H (eq. [5] column by
column) give x = (H^T R^-1 H)^-1 H^T R^-1 y with covariance (H^T R^-1 H)^-1, R being the
block-diagonal measurement noise. The residual r = y - H x gives chi^2 = r^T R^-1 r with
m - n degrees of freedom; a p-value below `alpha` flags data the model does not explain.
Parameters the chosen sequences cannot see are held at zero and reported as such.
"""

from __future__ import annotations

from collections.abc import Sequence as SeqType
from dataclasses import dataclass

import numpy as np

from station.srt.chisquare import chi2_sf
from station.srt.params import INDEX, N_PARAMS, PARAM_NAMES

#: Order in which parameters are held fixed when the sequences cannot separate them:
#: asymmetries first (they need sequences 1a-3a), then the rest from the end of the list.
_FIX_PREFERENCE = ("kxxx", "kyyy", "kzzz", "lxxx", "lyyy", "lzzz", *reversed(PARAM_NAMES))


class SolveError(ValueError):
    """The measurements cannot be solved (too few, or a singular system)."""


@dataclass(frozen=True)
class Solution:
    """x : (24,) estimated parameters (zero where fixed).  cov : (24, 24), zero rows for
    fixed parameters.  fixed : names held at zero (unobservable from these sequences).
    residuals : (m,) m/s^2.  chi2, dof, p_value : the residual check."""

    x: np.ndarray
    cov: np.ndarray
    fixed: tuple[str, ...]
    residuals: np.ndarray
    chi2: float
    dof: int
    p_value: float
    consistent: bool
    nuisance: np.ndarray | None = None  # estimated nuisance unknowns, when there were any

    @property
    def sigma(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diag(self.cov), 0.0, None))

    @property
    def residual_rms(self) -> float:
        return float(np.sqrt(np.mean(self.residuals**2))) if self.residuals.size else 0.0


def free_parameters(h: np.ndarray, tol: float = 1e-3) -> list[int]:
    """Indices of parameters to estimate: all, less a minimal set whose removal makes the
    columns of h independent (chosen in _FIX_PREFERENCE order). Columns that differ only
    by what earth rate adds (a relative 1e-4) count as dependent: that is no calibration."""
    free = list(range(N_PARAMS))
    hn = h / np.where(np.linalg.norm(h, axis=0) > 0, np.linalg.norm(h, axis=0), 1.0)

    def rank(cols: list[int]) -> int:
        if not cols:
            return 0
        s = np.linalg.svd(hn[:, cols], compute_uv=False)
        return int(np.sum(s > tol * s[0])) if s[0] > 0 else 0

    r = rank(free)
    for name in _FIX_PREFERENCE:
        if r == len(free):
            break
        j = INDEX[name]
        trial = [c for c in free if c != j]
        if rank(trial) == r:
            free = trial
    return free


def solve(
    h: np.ndarray,
    y: np.ndarray,
    r_blocks: SeqType[np.ndarray],
    alpha: float = 1e-3,
    nuisance: np.ndarray | None = None,
    nuisance_prior: np.ndarray | None = None,
    nuisance_rows: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> Solution:
    """Weighted least squares of y (m,) = h (m, 24) x with block-diagonal noise r_blocks.

    Each block is the (k, k) covariance of consecutive measurements (4 per sequence).
    nuisance : (m, q) sensitivity of y to q further unknowns (e.g. the residual of a gyro
        bias shared by all sequences), estimated with the parameters under the prior
        covariance nuisance_prior (q, q) and left out of the result: the parameters'
        covariance is then the marginal one, which includes what those unknowns cost.
    nuisance_rows : (a (k, q), z (k,), var (k,)): further measurements z = a nu of the
        nuisance unknowns alone, with independent noise variances (e.g. gyro window
        averages that see an azimuth error of the earth-rate frame).
    """
    h = np.asarray(h, dtype=float)
    y = np.asarray(y, dtype=float)
    m = y.size
    sizes = [b.shape[0] for b in r_blocks]
    if sum(sizes) != m or h.shape != (m, N_PARAMS):
        raise SolveError(f"shape mismatch: {m} measurements, H {h.shape}, noise {sum(sizes)}")
    if nuisance is None:  # no nuisance unknowns: the same problem with q = 0
        nuisance, nuisance_prior = np.zeros((m, 0)), np.zeros((0, 0))
    return _solve_augmented(h, y, r_blocks, alpha, nuisance, nuisance_prior, nuisance_rows)


def _solve_augmented(
    h: np.ndarray,
    y: np.ndarray,
    r_blocks: SeqType[np.ndarray],
    alpha: float,
    nuisance: np.ndarray,
    prior: np.ndarray | None,
    rows: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
) -> Solution:
    """`solve` with q >= 0 extra unknowns: they become extra columns, and their prior zero-mean
    pseudo-measurements (and any measurements of them alone) extra rows, of one augmented
    least-squares problem."""
    q = nuisance.shape[1]
    if prior is None or prior.shape != (q, q):
        raise SolveError("the nuisance unknowns need a (q, q) prior covariance")
    m = y.size
    a_rows, z_rows, var_rows = rows if rows is not None else (
        np.zeros((0, q)), np.zeros(0), np.zeros(0))
    k = z_rows.size
    free = free_parameters(h)
    ha = np.zeros((m + q + k, len(free) + q))
    ha[:m, : len(free)] = h[:, free]
    ha[:m, len(free) :] = nuisance
    ha[m : m + q, len(free) :] = np.eye(q)
    ha[m + q :, len(free) :] = a_rows
    ya = np.concatenate([y, np.zeros(q), z_rows])
    blocks = [*r_blocks, *([prior] if q else []), *(np.array([[v]]) for v in var_rows)]
    wy = np.empty(m + q + k)
    wh = np.empty_like(ha)
    i = 0
    for b in blocks:
        nb = b.shape[0]
        try:
            ll = np.linalg.cholesky(b)
        except np.linalg.LinAlgError:
            raise SolveError("a measurement noise covariance is not positive definite; "
                             "the window data are constant or corrupt") from None
        wy[i : i + nb] = np.linalg.solve(ll, ya[i : i + nb])
        wh[i : i + nb] = np.linalg.solve(ll, ha[i : i + nb])
        i += nb
    if m < len(free):
        raise SolveError(f"{m} measurements cannot determine {len(free)} parameters")
    qq, rr = np.linalg.qr(wh)
    xa = np.linalg.solve(rr, qq.T @ wy)
    rinv = np.linalg.inv(rr)
    cova = rinv @ rinv.T
    x = np.zeros(N_PARAMS)
    x[free] = xa[: len(free)]
    cov = np.zeros((N_PARAMS, N_PARAMS))
    cov[np.ix_(free, free)] = cova[: len(free), : len(free)]
    resid = y - h @ x - nuisance @ xa[len(free) :]
    wres = wy - wh @ xa
    chi2 = float(wres @ wres)
    dof = m + k - len(free)
    p = chi2_sf(chi2, dof) if dof > 0 else 1.0
    fixed = tuple(PARAM_NAMES[j] for j in range(N_PARAMS) if j not in free)
    return Solution(x, cov, fixed, resid, chi2, dof, p, p >= alpha,
                    xa[len(free) :] if q else None)
