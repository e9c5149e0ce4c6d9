"""Compensation coefficients (station/srt/compensation.py, docs/srt-math.md section 8).

The sensor model raw = (M + diag(asym) Sign(x)) x + bias dt and its inverse must round-trip
to rounding, asymmetry included; the update must compose as (I + E_new) = (I + E_old)
(I + dE), b_new = b_old + (I + E_old) db, so that processing data already compensated with
E_old and updating gives the same coefficients as processing the raw data.
"""

from __future__ import annotations

import numpy as np
import pytest

from station.srt.compensation import CoefficientSet, TriadCoefficients
from station.srt.params import INDEX, N_PARAMS, PARAM_NAMES

RNG_SEED = 11


def _triad(rng: np.random.Generator, size: float, asym: float, bias: float
           ) -> TriadCoefficients:
    return TriadCoefficients(np.eye(3) + rng.normal(size=(3, 3)) * size,
                             rng.normal(size=3) * asym, rng.normal(size=3) * bias)


def _increments(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """True increments (n, 3) of both signs, some exactly zero, and uneven intervals dt."""
    dt = 1e-3 * (1.0 + 0.2 * rng.random(n))
    x = rng.normal(size=(n, 3)) * 1e-3
    x[::17, 1] = 0.0
    return x, dt


@pytest.mark.parametrize(("size", "asym"), [(1e-4, 1e-5), (2e-2, 5e-3), (0.05, 0.1)])
def test_compensate_inverts_distort_asymmetry_included(size: float, asym: float) -> None:
    rng = np.random.default_rng(RNG_SEED)
    triad = _triad(rng, size, asym, bias=1e-2)
    x, dt = _increments(rng, 5000)
    raw = triad.distort(x, dt)
    back = triad.compensate(raw, dt)
    # exact to rounding: a few ulp of the raw values
    assert np.max(np.abs(back - x)) < 1e-15 * 50
    # and the model really was applied: without asymmetry handling the error is ~asym * |x|
    plain = TriadCoefficients(triad.matrix, np.zeros(3), triad.bias).compensate(raw, dt)
    assert np.max(np.abs(plain - x)) > 0.1 * np.max(np.abs(triad.asym)) * np.max(np.abs(x))


def test_compensate_refuses_an_asymmetry_it_cannot_invert() -> None:
    triad = TriadCoefficients(np.eye(3), np.array([0.6, 0.0, 0.0]), np.zeros(3))
    with pytest.raises(ValueError, match=r"asymmetry .* too large"):
        triad.compensate(np.ones((4, 3)), 1e-3)


def test_nominal_compensation_is_the_identity() -> None:
    rng = np.random.default_rng(RNG_SEED)
    x, dt = _increments(rng, 100)
    c = CoefficientSet.nominal()
    dth, dv = c.apply(x, 2 * x, dt)
    assert dth is x and np.array_equal(dv, 2 * x)
    assert c.errors() == {n: 0.0 for n in PARAM_NAMES}


def test_coefficient_set_apply_round_trips_both_triads() -> None:
    rng = np.random.default_rng(RNG_SEED + 1)
    c = CoefficientSet(_triad(rng, 1e-3, 1e-4, 1e-5), _triad(rng, 1e-3, 1e-4, 1e-2))
    w, dt = _increments(rng, 2000)
    f = rng.normal(size=(2000, 3)) * 1e-2
    dth, dv = c.apply(c.gyro.distort(w, dt), c.accel.distort(f, dt), dt)
    assert np.max(np.abs(dth - w)) < 1e-17 * 1e3
    assert np.max(np.abs(dv - f)) < 1e-15 * 1e2


def test_errors_round_trip_through_coefficients() -> None:
    # The 24 parameters -> compensation matrices -> the 24 parameters; the gyro
    # misalignment is symmetric in the MARS frame, k_ij = k_ji = n_ij / 2 [10].
    rng = np.random.default_rng(RNG_SEED + 2)
    errors = dict(zip(PARAM_NAMES, rng.normal(size=N_PARAMS) * 1e-4, strict=True))
    c = CoefficientSet.from_errors(errors, gyro_bias_radps=np.array([1e-6, -2e-6, 3e-6]))
    ulp1 = np.spacing(1.0)  # scale factors are stored as 1 + k
    assert c.errors() == pytest.approx(errors, abs=ulp1)
    mg = c.gyro.matrix
    assert mg[0, 1] == mg[1, 0] == pytest.approx(errors["nxy"] / 2, abs=1e-18)
    assert c.accel.matrix[0, 1] == pytest.approx(errors["mxy"], abs=1e-18)
    assert c.gyro_bias.tolist() == [1e-6, -2e-6, 3e-6]
    assert CoefficientSet.from_dict(c.as_dict()).errors() == pytest.approx(errors, abs=ulp1)


def _residual_vector(d_accel: np.ndarray, d_accel_bias: np.ndarray, d_gyro: np.ndarray
                     ) -> np.ndarray:
    """The 24-parameter vector of residual error matrices (no asymmetry)."""
    x = np.zeros(N_PARAMS)
    ax = "xyz"
    for i, a in enumerate(ax):
        x[INDEX[f"l{a * 2}"]] = d_accel[i, i]
        x[INDEX[f"k{a * 2}"]] = d_gyro[i, i]
        x[INDEX[f"l{a}"]] = d_accel_bias[i]
        for j, b in enumerate(ax):
            if i != j:
                x[INDEX[f"m{a}{b}"]] = d_accel[i, j]
    for a, b in ("xy", "yz", "zx"):
        i, j = ax.index(a), ax.index(b)
        x[INDEX[f"n{a}{b}"]] = d_gyro[i, j] + d_gyro[j, i]
    return x


def test_update_composes_with_the_old_compensation() -> None:
    # A sensor with matrix M_t and bias b_t, compensated with (M_o, b_o): the compensated
    # data show the residual I + dE = M_o^-1 M_t and db = M_o^-1 (b_t - b_o). Updating
    # (M_o, b_o) with them must give the sensor's own (M_t, b_t), exactly.
    rng = np.random.default_rng(RNG_SEED + 3)
    sym = rng.normal(size=(3, 3)) * 1e-3
    true_gyro = np.eye(3) + np.diag(rng.normal(size=3) * 1e-3) + (sym + sym.T) - np.diag(
        np.diag(sym + sym.T))
    true_accel = np.eye(3) + rng.normal(size=(3, 3)) * 1e-3
    true_bias = rng.normal(size=3) * 1e-2
    old = CoefficientSet.from_errors(
        dict(zip(PARAM_NAMES, rng.normal(size=N_PARAMS) * 3e-4, strict=True)))
    old = CoefficientSet(TriadCoefficients(old.gyro.matrix), TriadCoefficients(
        old.accel.matrix, np.zeros(3), old.accel.bias))  # no asymmetry in this case
    d_accel = np.linalg.solve(old.accel.matrix, true_accel) - np.eye(3)
    d_bias = np.linalg.solve(old.accel.matrix, true_bias - old.accel.bias)
    d_gyro = np.linalg.solve(old.gyro.matrix, true_gyro) - np.eye(3)
    new = old.updated(_residual_vector(d_accel, d_bias, d_gyro), np.zeros(3))
    assert new.accel.matrix == pytest.approx(true_accel, abs=1e-15)
    assert new.accel.bias == pytest.approx(true_bias, abs=1e-17)
    # The gyro result is kept symmetric off the diagonal (MARS): the 24 parameters carry
    # only the symmetric part of dE, and what the antisymmetric part A leaves after the
    # symmetrisation is the commutator (M_o A - A M_o) / 2, third order.
    anti = 0.5 * (d_gyro - d_gyro.T)
    third = 0.5 * (old.gyro.matrix @ anti - anti @ old.gyro.matrix)
    assert np.max(np.abs(anti)) > 1e-8  # the case does test the symmetrisation
    assert new.gyro.matrix == pytest.approx(true_gyro, abs=2 * np.max(np.abs(third)) + 1e-15)
    assert np.array_equal(new.gyro.matrix - np.diag(np.diag(new.gyro.matrix)),
                          (new.gyro.matrix - np.diag(np.diag(new.gyro.matrix))).T)
    # and compensating the raw data with the update gives the true values
    x, dt = _increments(rng, 500)
    raw = x @ true_accel.T + np.multiply.outer(dt, true_bias)
    assert new.accel.compensate(raw, dt) == pytest.approx(x, abs=1e-17)


def test_update_of_asymmetry_is_first_order_in_the_residual() -> None:
    # asym_new = asym_old + diag(M_old) dA: exact for a diagonal M_old, and the cross terms
    # it drops are of size |M_old - I| |dA|, which vanish as the iteration converges.
    rng = np.random.default_rng(RNG_SEED + 4)
    d_asym = rng.normal(size=3) * 1e-4
    x = np.zeros(N_PARAMS)
    for i, a in enumerate("xyz"):
        x[INDEX[f"l{a * 3}"]] = d_asym[i]
        x[INDEX[f"k{a * 3}"]] = -d_asym[i]
    diag_old = CoefficientSet(
        TriadCoefficients(np.diag([1.001, 0.999, 1.002]), np.full(3, 1e-5)),
        TriadCoefficients(np.diag([0.998, 1.003, 1.0]), np.full(3, -2e-5)))
    new = diag_old.updated(x, np.zeros(3))
    assert new.accel.asym == pytest.approx(np.full(3, -2e-5) + np.diag(diag_old.accel.matrix)
                                           * d_asym, abs=1e-20)
    assert new.gyro.asym == pytest.approx(np.full(3, 1e-5) - np.diag(diag_old.gyro.matrix)
                                          * d_asym, abs=1e-20)
    # A sensor with asymmetry, compensated with the update of a residual measured to first
    # order, is left with a second-order residual only.
    m_true = np.eye(3) + rng.normal(size=(3, 3)) * 1e-3
    a_true = rng.normal(size=3) * 1e-3
    truth = TriadCoefficients(m_true, a_true, np.zeros(3))
    first = TriadCoefficients(np.eye(3), np.zeros(3), np.zeros(3)).updated(
        m_true - np.eye(3), a_true, np.zeros(3), symmetric=False)
    xs, dt = _increments(rng, 2000)
    residual = first.compensate(truth.distort(xs, dt), dt) - xs
    assert np.max(np.abs(residual)) < 1e-15 * 10  # from nominal the update is exact
    second = first.updated(np.eye(3) * 1e-3, a_true * 0.1, np.zeros(3), symmetric=False)
    truth2 = TriadCoefficients(m_true @ (np.eye(3) * 1.001), a_true * 1.1, np.zeros(3))
    err = second.compensate(truth2.distort(xs, dt), dt) - xs
    # the dropped cross terms: |E_old| |dA| + |A_old| |dE|, relative to |x|
    bound = (np.max(np.abs(m_true - np.eye(3))) * 0.1 * np.max(np.abs(a_true))
             + np.max(np.abs(a_true)) * 1e-3) * 3
    assert np.max(np.abs(err)) < bound * np.max(np.abs(xs))
    assert np.max(np.abs(err)) > 0.0
