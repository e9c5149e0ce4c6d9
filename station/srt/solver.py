"""Weighted least squares over all sequences (docs/srt-math.md section 6) with a residual
check, nuisance unknowns, held parameters and honest scaling (docs/srt-math-extensions.md
eqs. [21]-[23]).

The stacked measurements y and the sensitivity H give x = (H^T R^-1 H)^-1 H^T R^-1 y with
covariance (H^T R^-1 H)^-1, R being the block-diagonal measurement noise. Nuisance unknowns
(azimuth errors of the earth-rate frame, bias changes) are further columns with a prior,
which enters as pseudo-measurements. The residual r = y - H x gives chi^2 = r^T R^-1 r on
m - n degrees of freedom; a p-value below `alpha` flags data the model does not explain,
and the parameter covariance is then scaled by the Birge ratio squared, chi^2 / dof [22].

Parameters outside the `free` set are held at their input values (zero update); their
prior variance P_h is carried into the covariance of the free ones through the leverage
L = (A^T W A)^-1 A^T W A_h: cov = R_B^2 (A^T W A)^-1 + L P_h L^T [21].
"""

from __future__ import annotations

from collections.abc import Sequence as SeqType
from dataclasses import dataclass, field, replace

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
    """x : (n,) estimated parameters (zero where fixed).  cov : (n, n), zero rows for fixed
    parameters, the honest covariance (scaled, with the held parameters' share).
    fixed : names held (unobservable from these sequences).  residuals : (m,) of the
    measurement rows (m/s^2, rad/s for gyro rows).  chi2, dof, p_value : the residual check.
    sigma_scale : the factor the noise part of the covariance was scaled by (the Birge
    ratio when the check failed and scaling is on, else 1).  cov_noise : (n, n) the
    unscaled covariance from the noise model alone.  leverage : (n_free, n_held) A_f^+ A_h
    in SI, how the free estimates absorb the held parameters' departures [21].
    """

    x: np.ndarray
    cov: np.ndarray
    fixed: tuple[str, ...]
    residuals: np.ndarray
    chi2: float
    dof: int
    p_value: float
    consistent: bool
    nuisance: np.ndarray | None = None  # estimated nuisance unknowns, when there were any
    sigma_scale: float = 1.0
    cov_noise: np.ndarray | None = field(default=None, repr=False)
    leverage: np.ndarray | None = field(default=None, repr=False)
    names: tuple[str, ...] = PARAM_NAMES

    @property
    def sigma(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diag(self.cov), 0.0, None))

    @property
    def birge_ratio(self) -> float:
        """sqrt(chi^2 / dof), 1 without degrees of freedom [22]."""
        return float(np.sqrt(self.chi2 / self.dof)) if self.dof > 0 else 1.0


def free_parameters(h: np.ndarray, tol: float = 1e-3) -> list[int]:
    """Indices of parameters to estimate: all, less a minimal set whose removal makes the
    columns of h independent (chosen in _FIX_PREFERENCE order). Columns that differ only
    by what earth rate adds (a relative 1e-4) count as dependent: that is no calibration.

    The processing decides this structurally instead (`observability.structural`); this
    data-based form stays for callers of `solve`."""
    norms = np.linalg.norm(h, axis=0)
    # A column of rounding (1e-15 of the largest) is a parameter not seen at all.
    free = [j for j in range(N_PARAMS) if norms[j] > 1e-12 * norms.max()]
    hn = h / np.where(norms > 0, norms, 1.0)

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


@dataclass(frozen=True)
class RowBlock:
    """Measurements with correlated noise: y (k,) = a (k, n) x + b (k, q) nu + noise of
    covariance cov (k, k); n parameters, q nuisance unknowns."""

    a: np.ndarray
    b: np.ndarray
    y: np.ndarray
    cov: np.ndarray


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
    Parameters the data cannot separate (`free_parameters`) are held at zero, with no
    prior and no Birge scaling: `solve_blocks` is the general form.
    """
    h = np.asarray(h, dtype=float)
    y = np.asarray(y, dtype=float)
    m = y.size
    sizes = [b.shape[0] for b in r_blocks]
    if sum(sizes) != m or h.shape != (m, N_PARAMS):
        raise SolveError(f"shape mismatch: {m} measurements, H {h.shape}, noise {sum(sizes)}")
    if nuisance is None:  # no nuisance unknowns: the same problem with q = 0
        nuisance, nuisance_prior = np.zeros((m, 0)), np.zeros((0, 0))
    q = nuisance.shape[1]
    if nuisance_prior is None or nuisance_prior.shape != (q, q):
        raise SolveError("the nuisance unknowns need a (q, q) prior covariance")
    blocks, i = [], 0
    for b in r_blocks:
        k = b.shape[0]
        blocks.append(RowBlock(h[i : i + k], nuisance[i : i + k], y[i : i + k], b))
        i += k
    if nuisance_rows is not None:
        a_rows, z_rows, var_rows = nuisance_rows
        for r in range(z_rows.size):
            blocks.append(RowBlock(np.zeros((1, N_PARAMS)), a_rows[r : r + 1],
                                   z_rows[r : r + 1], np.array([[var_rows[r]]])))
    sol = solve_blocks(blocks, free_parameters(h), alpha, nuisance_prior, birge=False)
    return replace(sol, residuals=sol.residuals[:m])  # the residuals of y alone


def solve_blocks(
    blocks: SeqType[RowBlock],
    free: SeqType[int],
    alpha: float,
    nuisance_prior: np.ndarray,
    nuisance_prior_y: np.ndarray | None = None,
    held_variance: np.ndarray | None = None,
    birge: bool = True,
    names: tuple[str, ...] = PARAM_NAMES,
) -> Solution:
    """The least-squares problem of the given row blocks, with the parameters outside `free`
    held at zero (their input values).

    nuisance_prior : (q, q) prior covariance of the nuisance unknowns; nuisance_prior_y :
        (q,) what their prior says of the update (the prior mean less the current value;
        zero by default), entered as pseudo-measurements.
    held_variance : (n,) prior variance of each parameter, used for the held ones [21].
    birge : scale the noise part of the covariance by chi^2 / dof when the chi-square test
        fails [22].
    """
    if not blocks:
        raise SolveError("no measurements")
    n = blocks[0].a.shape[1]
    q = nuisance_prior.shape[0]
    free = list(free)
    held = [j for j in range(n) if j not in free]
    a = np.vstack([b.a for b in blocks])
    bb = np.vstack([b.b for b in blocks]) if q else np.zeros((a.shape[0], 0))
    y = np.concatenate([b.y for b in blocks])
    m = y.size
    if m < len(free):
        raise SolveError(f"{m} measurements cannot determine {len(free)} parameters")
    if bb.shape[1] != q:
        raise SolveError("the nuisance unknowns need a (q, q) prior covariance")
    ha = np.zeros((m + q, len(free) + q))
    ha[:m, : len(free)] = a[:, free]
    ha[:m, len(free) :] = bb
    ha[m:, len(free) :] = np.eye(q)
    hh = np.zeros((m + q, len(held)))
    hh[:m] = a[:, held]
    ya = np.concatenate([y, np.zeros(q) if nuisance_prior_y is None else nuisance_prior_y])
    covs = [b.cov for b in blocks] + ([nuisance_prior] if q else [])
    wy = np.empty(m + q)
    wh = np.empty_like(ha)
    whh = np.empty_like(hh)
    i = 0
    for c in covs:
        k = c.shape[0]
        try:
            ll = np.linalg.cholesky(c)
        except np.linalg.LinAlgError:
            raise SolveError("a measurement noise covariance is not positive definite; "
                             "the window data are constant or corrupt") from None
        wy[i : i + k] = np.linalg.solve(ll, ya[i : i + k])
        wh[i : i + k] = np.linalg.solve(ll, ha[i : i + k])
        whh[i : i + k] = np.linalg.solve(ll, hh[i : i + k])
        i += k
    qq, rr = np.linalg.qr(wh)
    if rr.size and np.min(np.abs(np.diag(rr))) <= 1e-13 * np.max(np.abs(np.diag(rr))):
        raise SolveError("the free parameters are not separable from these measurements")
    xa = np.linalg.solve(rr, qq.T @ wy)
    rinv = np.linalg.inv(rr)
    cova = rinv @ rinv.T
    nf = len(free)
    wres = wy - wh @ xa
    chi2 = float(wres @ wres)
    dof = m - nf
    p = chi2_sf(chi2, dof) if dof > 0 else 1.0
    consistent = p >= alpha
    scale = 1.0
    if birge and not consistent and dof > 0:
        scale = max(1.0, float(np.sqrt(chi2 / dof)))  # [22]
    x = np.zeros(n)
    x[free] = xa[:nf]
    cov_noise = np.zeros((n, n))
    cov_noise[np.ix_(free, free)] = cova[:nf, :nf]
    cov = cov_noise * scale**2
    lev = np.zeros((nf, len(held)))
    if held:
        lev = np.linalg.solve(rr, qq.T @ whh)[:nf]  # A_f^+ A_h in the whitened problem
        if held_variance is not None:
            ph = np.asarray(held_variance, dtype=float)[held]
            cov[np.ix_(free, free)] += (lev * ph) @ lev.T  # [21]
    resid = y - a[:, free] @ xa[:nf] - bb @ xa[nf:]
    fixed = tuple(names[j] for j in held)
    return Solution(x, cov, fixed, resid, chi2, dof, p, consistent,
                    xa[nf:] if q else None, scale, cov_noise, lev, names)
