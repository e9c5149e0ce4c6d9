"""Attitude from the gyros, eq. [2] (station/srt/attitude.py), against scipy's Rotation.

scipy.spatial.transform.Rotation is an independent implementation of the same quaternion
algebra; its quaternions are (x, y, z, w) unless asked for scalar first, ours are rows
(w, x, y, z). The discrete form of eq. [2] is checked on a motion whose attitude is known
in closed form, with earth rate made large so that a sign or frame slip shows at once.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from station.srt.attitude import (
    Attitude,
    coning_corrected,
    prefix_product,
    quat_from_rotvec,
    quat_multiply,
    quat_to_matrix,
)


def _ours(r: Rotation) -> np.ndarray:
    """scipy rotations (N,) as our (4, N) quaternion rows."""
    return r.as_quat(scalar_first=True).T


def _angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation angles (N,) of a_k^T b_k for rotation matrices (N, 3, 3)."""
    return Rotation.from_matrix(np.einsum("nji,njk->nik", a, b)).magnitude()


@pytest.mark.parametrize("scale", [1e-7, 1e-4, 2e-3, 0.3, 3.0])
def test_rotation_vector_to_quaternion(scale: float) -> None:
    # both branches: the series below 1e-3 rad and sin/cos above, up to near pi
    rng = np.random.default_rng(1)
    phi = rng.normal(size=(500, 3))
    phi *= scale / np.max(np.linalg.norm(phi, axis=1))
    q = quat_from_rotvec(phi)
    assert q == pytest.approx(_ours(Rotation.from_rotvec(phi)), abs=2e-16)
    assert np.sum(q * q, axis=0) == pytest.approx(1.0, abs=2e-15)


def test_quaternion_product_and_matrix_match_scipy() -> None:
    rng = np.random.default_rng(2)
    p, q = Rotation.random(200, random_state=rng), Rotation.random(200, random_state=rng)
    # q_C^A = q_B^A q_C^B: scipy's p * q applies q first, then p
    assert quat_to_matrix(quat_multiply(_ours(p), _ours(q))) == pytest.approx(
        (p * q).as_matrix(), abs=4e-15)
    assert quat_to_matrix(_ours(p)) == pytest.approx(p.as_matrix(), abs=1e-15)
    one = quat_to_matrix(_ours(p[0]))
    assert one.shape == (3, 3) and one == pytest.approx(p[0].as_matrix(), abs=1e-15)


@pytest.mark.parametrize("n", [1, 5, 16, 17, 255, 4099])
def test_prefix_product_is_the_running_product(n: int) -> None:
    # n = 4099 exercises the recursion (more blocks than one block holds).
    rng = np.random.default_rng(3)
    steps = Rotation.from_rotvec(rng.normal(size=(n, 3)) * 0.05)
    running = [steps[0]]
    for k in range(1, n):
        running.append(running[-1] * steps[k])
    expected = Rotation.concatenate(running).as_matrix()
    got = quat_to_matrix(prefix_product(_ours(steps)))
    # rounding grows with the number of products: about sqrt(n) ulp
    assert np.max(_angle_between(got, expected)) < 1e-15 * (10 + 2 * np.sqrt(n))


def _body_motion(n: int, rate_hz: float) -> tuple[np.ndarray, Rotation, np.ndarray]:
    """A tumbling IMU: C_B^BStrt(t) = Exp(a t) Exp(b sin(t)) for two fixed body vectors
    (smooth, not about one axis). Returns t (n,) at the end of each increment, the true
    C_B^BStrt at those times, and the constant earth rate in B_Strt (made 1e4 times the
    real one, so that a sign error in eq. [2] would be 4 mrad here)."""
    t = np.arange(1, n + 1) / rate_hz
    a = np.array([0.3, -0.2, 0.5])
    b = np.array([0.0, 0.4, 0.1])
    c_b_bstrt = Rotation.from_rotvec(np.outer(t, a)) * Rotation.from_rotvec(np.outer(np.sin(t), b))
    w_ie = 7.292115e-5 * 1e4 * np.array([0.5, -0.1, -0.86])
    return t, c_b_bstrt, w_ie


def _exact_increments(t: np.ndarray, c_b_bstrt: Rotation, w_ie: np.ndarray) -> np.ndarray:
    """The rotation vectors phi_k of C_B^I(t_k-1)^T C_B^I(t_k), the inertial attitude being
    C_B^I = Exp((w_ie x) t) C_B^BStrt (the earth-fixed B_Strt turns with the earth)."""
    c_b_i = Rotation.from_rotvec(np.outer(t, w_ie)) * c_b_bstrt
    first = Rotation.identity()
    prev = Rotation.concatenate([first, c_b_i[:-1]])
    return (prev.inv() * c_b_i).as_rotvec()


def test_attitude_follows_a_known_motion_with_earth_rate() -> None:
    t, truth, w_ie = _body_motion(6000, rate_hz=200.0)
    phi = _exact_increments(t, truth, w_ie)
    att = Attitude(phi, t, 0.0, w_ie)
    idx = np.arange(t.size)
    got = quat_to_matrix(att.at_ends(idx))
    # 30 s of tumbling, 6000 products: exact to rounding
    assert np.max(_angle_between(got, truth.as_matrix())) < 1e-12
    assert att.matrix_at_end(4321) == pytest.approx(truth[4321].as_matrix(), abs=1e-12)
    # the earth rate is removed with the right sign: without it the error is w_e t
    no_earth = quat_to_matrix(Attitude(phi, t, 0.0, np.zeros(3)).at_ends(idx))
    assert np.max(_angle_between(no_earth, truth.as_matrix())) > 0.1


def test_attitude_at_the_middle_of_each_increment_is_the_slerp_midpoint() -> None:
    t, truth, w_ie = _body_motion(400, rate_hz=100.0)
    att = Attitude(_exact_increments(t, truth, w_ie), t, 0.0, w_ie)
    times = np.concatenate([[0.0], t])
    slerp = Slerp(times, Rotation.concatenate([Rotation.identity(), truth]))
    mids = 0.5 * (times[:-1] + times[1:])
    expected = slerp(mids).as_matrix()
    for idx in (np.arange(400), np.arange(37, 210), np.array([0, 5, 399, 120])):
        got = att.matrices_at_middles(idx)
        assert np.max(_angle_between(got, expected[idx])) < 1e-13


def test_coning_correction_reduces_the_attitude_error_of_coning_motion() -> None:
    # Classic coning: the body axis z sweeps a cone. The gyros deliver integrated rates
    # (dtheta = integral of w dt), which differ from the rotation vectors of the attitude
    # change by the coning term; the two-sample correction must remove most of it.
    rate_hz, n, sub = 100.0, 1000, 64
    half_angle, omega = 0.05, 2 * np.pi * 2.0
    tt = np.arange(n * sub + 1) / (rate_hz * sub)
    cone = (Rotation.from_rotvec(np.outer(tt, [0.0, 0.0, omega]))
            * Rotation.from_rotvec([half_angle, 0.0, 0.0])
            * Rotation.from_rotvec(np.outer(tt, [0.0, 0.0, -omega])))
    # what the gyros integrate: the body rate over each sample, as the sum of the rotation
    # vectors of 64 sub-steps (each the integral of the rate over its sub-step, to
    # third order in the sub-step)
    sub_steps = (cone[:-1].inv() * cone[1:]).as_rotvec()
    dtheta = sub_steps.reshape(n, sub, 3).sum(axis=1)
    t = tt[sub::sub]
    idx = np.arange(n)
    truth = (cone[0].inv() * cone[sub::sub]).as_matrix()
    plain = Attitude(dtheta, t, 0.0, np.zeros(3)).at_ends(idx)
    corrected = Attitude(dtheta, t, 0.0, np.zeros(3), coning=True).at_ends(idx)
    err_plain = _angle_between(quat_to_matrix(plain), truth)[-1]
    err_coned = _angle_between(quat_to_matrix(corrected), truth)[-1]
    assert err_plain > 1e-4  # coning drift over 10 s
    assert err_coned < err_plain / 100  # 4e-4 rad down to 2e-6 here
    assert coning_corrected(dtheta[:1]) == pytest.approx(dtheta[:1])
