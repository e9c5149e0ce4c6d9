"""The weighted least squares of station/srt/solver.py on synthetic linear problems.

Problems with a known truth and known Gaussian noise: the estimate's scatter over many
noise draws must match the reported covariance, the chi-square must follow its
distribution on the stated degrees of freedom, and unobservable parameters must be named.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.special import gammaincc

from station.srt.chisquare import chi2_sf, gamma_q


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
