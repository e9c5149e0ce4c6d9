"""Attitude of the IMU in the start frame from its own gyros, equation [2] (SRT-MATH.md 4).

    C_B^BStrt(t_k) = Exp(-(w_IE^BStrt x) (t_k - t_SeqStrt)) C_B^I(t_k),
    C_B^I(t_k) = C_B^I(t_k-1) Exp((phi_k x)),   phi_k = dtheta_k (+ coning correction)

The product over samples is associative, so it is computed as a parallel prefix product of
unit quaternions (O(N) work in O(log N) vectorised numpy passes), not a Python loop.
Quaternions are [w, x, y, z] (Hamilton), q_B^A rotating B-frame vectors into frame A.
"""

from __future__ import annotations

import numpy as np


def quat_multiply(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product p * q of quaternion arrays of shape (..., 4)."""
    pw, px, py, pz = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    qw, qx, qy, qz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def quat_from_rotvec(phi: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) of rotation vectors (..., 3), exact for small angles."""
    phi = np.asarray(phi, dtype=float)
    th2 = np.einsum("...i,...i->...", phi, phi)
    small = th2 < 1e-8
    th = np.sqrt(th2)
    safe = np.where(small, 1.0, th)
    # sin(th/2)/th and cos(th/2), with their Taylor series below 1e-4 rad.
    s = np.where(small, 0.5 - th2 / 48.0 + th2 * th2 / 3840.0, np.sin(0.5 * safe) / safe)
    c = np.where(small, 1.0 - th2 / 8.0 + th2 * th2 / 384.0, np.cos(0.5 * safe))
    return np.concatenate([c[..., None], s[..., None] * phi], axis=-1)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4)."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    out = np.empty((*q.shape[:-1], 3, 3))
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - w * z)
    out[..., 0, 2] = 2 * (x * z + w * y)
    out[..., 1, 0] = 2 * (x * y + w * z)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - w * x)
    out[..., 2, 0] = 2 * (x * z - w * y)
    out[..., 2, 1] = 2 * (y * z + w * x)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def prefix_product(q: np.ndarray) -> np.ndarray:
    """Ordered prefix products q_0, q_0 q_1, ..., q_0 ... q_n-1 of quaternions (n, 4).

    Pairs are combined recursively (the classic work-efficient scan), so the cost is
    about two quaternion products per element.
    """
    n = q.shape[0]
    if n <= 1:
        return q.copy()
    m = n // 2
    pairs = quat_multiply(q[0 : 2 * m : 2], q[1 : 2 * m : 2])
    sp = prefix_product(pairs)  # sp[j] = q_0 ... q_(2j+1)
    out = np.empty_like(q)
    out[0] = q[0]
    out[1 : 2 * m : 2] = sp
    evens = np.arange(2, n, 2)
    if evens.size:
        out[evens] = quat_multiply(sp[(evens // 2) - 1], q[evens])
    return out


def coning_corrected(dtheta: np.ndarray) -> np.ndarray:
    """phi_k = dtheta_k + (dtheta_k-1 x dtheta_k) / 12, the classic two-sample coning term."""
    phi = dtheta.copy()
    if dtheta.shape[0] > 1:
        phi[1:] += np.cross(dtheta[:-1], dtheta[1:]) / 12.0
    return phi


def attitude_quaternions(
    dtheta: np.ndarray, t: np.ndarray, t0: float, w_ie_bstrt: np.ndarray, coning: bool = False
) -> np.ndarray:
    """q_B^BStrt at the end of every increment, shape (N, 4) (eq. [2]).

    dtheta : (N, 3) rad, gyro angle increments (already compensated), increment k covering
        (t[k-1], t[k]]; the attitude is the identity at t0 (the end of the increment before
        the first one given).
    t : (N,) s.   w_ie_bstrt : (3,) rad/s, earth rate in the start frame.
    """
    phi = coning_corrected(dtheta) if coning else dtheta
    q_bi = prefix_product(quat_from_rotvec(phi))
    q_earth = quat_from_rotvec(-np.outer(t - t0, w_ie_bstrt))
    return quat_multiply(q_earth, q_bi)


def half_step(q_end: np.ndarray, dtheta: np.ndarray, t: np.ndarray, dt: np.ndarray,
              w_ie_bstrt: np.ndarray) -> np.ndarray:
    """Attitude at the middle of each increment, (N, 4), from the end attitude:
    q_mid = Exp(+w_ie dt/2) q_end Exp(-dtheta/2), used to rotate the velocity increment
    of that interval into the start frame."""
    back = quat_from_rotvec(-0.5 * dtheta)
    fwd = quat_from_rotvec(np.outer(0.5 * dt, w_ie_bstrt))
    return quat_multiply(fwd, quat_multiply(q_end, back))
