"""The weighted least squares of station/srt/solver.py on synthetic linear problems.

Problems with a known truth and known Gaussian noise: the estimate's scatter over many
noise draws must match the reported covariance, the chi-square must follow its
distribution on the stated degrees of freedom, and unobservable parameters must be named.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats
from scipy.linalg import block_diag
from scipy.special import gammaincc

from station.srt.chisquare import chi2_sf, gamma_q
from station.srt.model import sensitivity
from station.srt.params import DISPLAY_SCALE, INDEX, N_PARAMS
from station.srt.sequences import SEQUENCES, TABLE1_ORDER
from station.srt.solver import SolveError, solve


@pytest.mark.parametrize("dof", [1, 2, 3, 7, 44, 45, 100, 517])
def test_chi2_sf_matches_scipy(dof: int) -> None:
    # From far below to far above the mean, into the 1e-100 tail.
    for x in dof * np.concatenate([np.geomspace(1e-6, 1.0, 25), np.linspace(1.0, 12.0, 45)]):
        ref = float(gammaincc(dof / 2.0, x / 2.0))
        assert chi2_sf(float(x), dof) == pytest.approx(ref, rel=1e-12, abs=1e-300)


def test_chi2_sf_closed_forms_and_edges() -> None:
    for x in (0.1, 1.0, 5.0, 30.0):
        assert chi2_sf(x, 2) == pytest.approx(math.exp(-x / 2), rel=1e-14)  # 2 dof: e^(-x/2)
        assert chi2_sf(x, 1) == pytest.approx(math.erfc(math.sqrt(x / 2)), rel=1e-13)
    assert chi2_sf(0.0, 10) == 1.0 and chi2_sf(-1.0, 10) == 1.0
    assert chi2_sf(math.inf, 10) == 0.0
    assert math.isnan(chi2_sf(math.nan, 10))
    assert gamma_q(3.5, 0.0) == 1.0
    with pytest.raises(ValueError, match="degrees of freedom"):
        chi2_sf(1.0, 0)


# -- the least squares on a synthetic linear problem -------------------------------------

G = 9.80665
TRIALS = 1500
#: Bounds in standard errors of the Monte Carlo statistic: far beyond sampling scatter
#: (the largest of ~300 normal deviates is about 3.5), far below a real error (a covariance
#: off by 25 % moves the whitened diagonal by 10 standard errors at 1500 trials).
Z = 5.0


def _problem(ids: tuple[str, ...], seed: int) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Table 1's nominal sensitivity (eq. [5] stacked) for `ids`, a truth of tactical size
    and a known, correlated 4x4 noise covariance per sequence (about 3 micro-g)."""
    h = sensitivity([SEQUENCES[s] for s in ids], G)
    rng = np.random.default_rng(seed)
    x0 = rng.normal(size=N_PARAMS) * 50.0 * DISPLAY_SCALE
    blocks = []
    for _ in ids:
        a = rng.normal(size=(4, 4))
        blocks.append((a @ a.T / 4.0 + 0.5 * np.eye(4)) * (3e-5) ** 2)
    return h, x0, blocks


def _draw(rng: np.random.Generator, blocks: list[np.ndarray], scale: float = 1.0) -> np.ndarray:
    return np.concatenate([np.linalg.cholesky(b) @ rng.normal(size=4) for b in blocks]) * scale


def _whitened(samples: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """The sample covariance of `samples` (K, n) about `mean`, whitened by `cov`: I if the
    scatter is what `cov` says."""
    d = samples - mean
    s = d.T @ d / len(d)
    li = np.linalg.inv(np.linalg.cholesky(cov))
    return li @ s @ li.T


def test_covariance_is_the_weighted_normal_matrix_inverse() -> None:
    h, x0, blocks = _problem(TABLE1_ORDER, seed=1)
    sol = solve(h, h @ x0, blocks)
    r_inv = np.linalg.inv(block_diag(*blocks))
    assert sol.cov == pytest.approx(np.linalg.inv(h.T @ r_inv @ h), rel=1e-8, abs=0.0)
    assert sol.x == pytest.approx(x0, rel=1e-8)  # noise-free data: the truth exactly
    assert sol.fixed == () and sol.dof == 68 - 24 and sol.chi2 < 1e-12


def test_monte_carlo_scatter_and_chi_square_match_the_stated_noise() -> None:
    h, x0, blocks = _problem(TABLE1_ORDER, seed=2)
    rng = np.random.default_rng(20)
    sols = [solve(h, h @ x0 + _draw(rng, blocks), blocks) for _ in range(TRIALS)]
    cov = sols[0].cov
    xs = np.array([s.x for s in sols])
    # unbiased: each mean within Z standard errors of the truth
    assert np.all(np.abs(xs.mean(axis=0) - x0) < Z * np.sqrt(np.diag(cov) / TRIALS))
    w = _whitened(xs, x0, cov)
    assert np.all(np.abs(np.diag(w) - 1.0) < Z * np.sqrt(2.0 / TRIALS))
    assert np.all(np.abs(w - np.diag(np.diag(w))) < Z / np.sqrt(TRIALS))
    # chi-square on m - n = 44 degrees of freedom, and uniform p-values
    chi2 = np.array([s.chi2 for s in sols])
    assert {s.dof for s in sols} == {44}
    assert abs(chi2.mean() - 44.0) < Z * np.sqrt(2.0 * 44.0 / TRIALS)
    assert abs(chi2.var() - 88.0) < Z * np.sqrt(8.0 * 44.0 * (44.0 + 6.0) / TRIALS)
    p = np.array([s.p_value for s in sols])
    assert np.allclose(p, [chi2_sf(c, 44) for c in chi2], rtol=1e-12)
    assert stats.kstest(p, "uniform").pvalue > 1e-3
    assert np.mean([s.consistent for s in sols]) > 0.99  # alpha = 1e-3


def test_chi_square_flags_noise_larger_than_stated() -> None:
    h, x0, blocks = _problem(TABLE1_ORDER, seed=3)
    rng = np.random.default_rng(30)
    sols = [solve(h, h @ x0 + _draw(rng, blocks, scale=2.0), blocks) for _ in range(300)]
    chi2 = np.array([s.chi2 for s in sols])
    assert abs(chi2.mean() / 44.0 - 4.0) < 0.4  # four times the stated variance
    # chi2/4 ~ chi2(44): below the alpha = 1e-3 threshold (81.4) times 1/4 with p ~ 1e-3
    assert np.mean([s.consistent for s in sols]) < 0.02


def test_unobservable_parameters_are_held_and_their_combination_reported() -> None:
    # Without the reversed sequences 1a-3a every rotation is positive: the gyro scale
    # factors and asymmetries enter only as k + kxxx, so the asymmetries are held at zero
    # and the scale-factor estimates are the combinations.
    ids = tuple(s for s in TABLE1_ORDER if not s.endswith("a"))
    h, x0, blocks = _problem(ids, seed=4)
    rng = np.random.default_rng(40)
    sols = [solve(h, h @ x0 + _draw(rng, blocks), blocks) for _ in range(600)]
    s0 = sols[0]
    assert s0.fixed == ("kxxx", "kyyy", "kzzz")
    held = [INDEX[n] for n in s0.fixed]
    assert np.all(s0.x[held] == 0.0) and np.all(s0.cov[held] == 0.0)
    assert s0.dof == 56 - 21
    combo = x0.copy()
    for axis in "xyz":
        combo[INDEX[f"k{axis * 2}"]] += x0[INDEX[f"k{axis * 3}"]]
        combo[INDEX[f"k{axis * 3}"]] = 0.0
    free = [j for j in range(N_PARAMS) if j not in held]
    xs = np.array([s.x for s in sols])[:, free]
    cov = s0.cov[np.ix_(free, free)]
    assert np.all(np.abs(xs.mean(axis=0) - combo[free]) < Z * np.sqrt(np.diag(cov) / 600))
    w = _whitened(xs, combo[free], cov)
    assert np.all(np.abs(np.diag(w) - 1.0) < Z * np.sqrt(2.0 / 600))


def test_nuisance_unknowns_give_the_marginal_covariance() -> None:
    # Two nuisance unknowns (like the azimuths of the earth-rate frame of two start
    # orientations), drawn from their prior in every trial, and three direct measurements
    # of them: the parameters' reported covariance must be their whole scatter.
    h, x0, blocks = _problem(TABLE1_ORDER, seed=5)
    rng = np.random.default_rng(50)
    m = h.shape[0]
    col = rng.normal(size=(m, 2)) * G * 1e-3  # sensitivity to each nuisance, m/s^2 per rad
    prior = np.diag([3e-3, 2e-3]) ** 2
    a_rows = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    var_rows = np.array([1e-3, 2e-3, 1.5e-3]) ** 2
    sols, truths = [], []
    for _ in range(TRIALS):
        nu = np.sqrt(np.diag(prior)) * rng.normal(size=2)
        z = a_rows @ nu + np.sqrt(var_rows) * rng.normal(size=3)
        y = h @ x0 + col @ nu + _draw(rng, blocks)
        sols.append(solve(h, y, blocks, nuisance=col, nuisance_prior=prior,
                          nuisance_rows=(a_rows, z, var_rows)))
        truths.append(nu)
    cov = sols[0].cov
    xs = np.array([s.x for s in sols])
    w = _whitened(xs, x0, cov)
    assert np.all(np.abs(np.diag(w) - 1.0) < Z * np.sqrt(2.0 / TRIALS))
    # the marginal covariance is larger than the one that ignores the nuisance
    plain = solve(h, h @ x0, blocks).cov
    assert np.all(np.diag(cov) >= np.diag(plain) * (1 - 1e-9))
    assert np.max(np.diag(cov) / np.diag(plain)) > 1.05
    # chi-square on m + 3 - 24 (the prior rows add as many rows as unknowns)
    chi2 = np.array([s.chi2 for s in sols])
    assert {s.dof for s in sols} == {m + 3 - 24}
    assert abs(chi2.mean() - (m + 3 - 24)) < Z * np.sqrt(2.0 * (m + 3 - 24) / TRIALS)
    nu_err = np.array([s.nuisance for s in sols]) - np.array(truths)
    assert np.all(np.abs(nu_err.mean(axis=0)) < Z * np.sqrt(np.diag(prior) / TRIALS))


def test_bad_input_is_refused_with_a_reason() -> None:
    h, x0, blocks = _problem(TABLE1_ORDER, seed=6)
    with pytest.raises(SolveError, match="shape mismatch"):
        solve(h[:-1], h @ x0, blocks)
    bad = [*blocks[:-1], np.zeros((4, 4))]
    with pytest.raises(SolveError, match="not positive definite"):
        solve(h, h @ x0, bad)
    h2, x2, b2 = _problem(("1", "2"), seed=7)  # 8 measurements for 24 parameters
    sol = solve(h2, h2 @ x2, b2)
    assert len(sol.fixed) >= 24 - 8  # what two sequences cannot see is held, not guessed
    with pytest.raises(SolveError, match="prior covariance"):
        solve(h, h @ x0, blocks, nuisance=np.zeros((68, 1)), nuisance_prior=np.eye(2))
