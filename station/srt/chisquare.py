"""The chi-square survival function, for the residual check of the solver.

`chi2_sf(chi2, dof)` is the probability that a chi-square variable on `dof` degrees of
freedom exceeds `chi2`: the regularised upper incomplete gamma function Q(dof/2, chi2/2).
Computed here with `math.lgamma` (a series below the mean, a continued fraction above it)
rather than imported from scipy.special, whose import alone costs more than a whole
offline processing start-up should (docs/architecture.md, start-up cost). It agrees with
scipy.special.gammaincc to 1e-13 relative up to 100 degrees of freedom and 1e-12 up to
1000 (the rounding of a log(x) - lgamma(a) grows with a), tests/test_srt_solver.py.
"""

from __future__ import annotations

import math

_EPS = 1e-16  # relative size of the last term kept
_MAX_TERMS = 100_000
_TINY = 1e-300  # keeps the continued fraction's denominators away from zero


def chi2_sf(chi2: float, dof: float) -> float:
    """P(X > chi2) for X chi-square on `dof` > 0 degrees of freedom; 1.0 for chi2 <= 0."""
    if not dof > 0:
        raise ValueError(f"degrees of freedom must be positive, got {dof}")
    if math.isnan(chi2):
        return math.nan
    if chi2 <= 0.0:
        return 1.0
    if math.isinf(chi2):
        return 0.0
    return gamma_q(0.5 * dof, 0.5 * chi2)


def gamma_q(a: float, x: float) -> float:
    """Regularised upper incomplete gamma Q(a, x) = Gamma(a, x) / Gamma(a), a > 0, x >= 0."""
    if x <= 0.0:
        return 1.0
    # log of x^a e^-x / Gamma(a), the factor both expansions share
    log_front = a * math.log(x) - x - math.lgamma(a)
    if x < a + 1.0:
        return max(0.0, 1.0 - _lower_series(a, x, log_front))
    return _upper_fraction(a, x, log_front)


def _lower_series(a: float, x: float, log_front: float) -> float:
    """P(a, x) = x^a e^-x / Gamma(a) * sum_n x^n / (a (a+1) ... (a+n)); converges fast
    for x < a + 1."""
    term = total = 1.0 / a
    ap = a
    for _ in range(_MAX_TERMS):
        ap += 1.0
        term *= x / ap
        total += term
        if abs(term) < abs(total) * _EPS:
            return total * math.exp(log_front)
    raise ArithmeticError(f"incomplete gamma series did not converge (a={a}, x={x})")


def _upper_fraction(a: float, x: float, log_front: float) -> float:
    """Q(a, x) = x^a e^-x / Gamma(a) * 1 / (x + 1 - a - 1 (1 - a) / (x + 3 - a - 2 (2 - a) /
    (x + 5 - a - ...))), evaluated by the modified Lentz method; converges for x >= a + 1."""
    b = x + 1.0 - a
    c = 1.0 / _TINY
    d = 1.0 / b
    h = d
    for i in range(1, _MAX_TERMS):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = _TINY if abs(d) < _TINY else d
        c = b + an / c
        c = _TINY if abs(c) < _TINY else c
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < _EPS:
            return math.exp(log_front) * h
    raise ArithmeticError(f"incomplete gamma continued fraction did not converge (a={a}, x={x})")
