"""Attitude of the IMU in the start frame from its own gyros, equation [2].

docs/srt-math.md section 4.

    C_B^BStrt(t_k) = Exp(-(w_IE^BStrt x) (t_k - t_SeqStrt)) C_B^I(t_k),
    C_B^I(t_k) = C_B^I(t_k-1) Exp((phi_k x)),   phi_k = dtheta_k (+ coning correction)

The product over samples is associative, so it is computed as a blocked prefix product of
unit quaternions (about two products per sample in vectorised numpy passes), not a Python
loop over samples. Quaternion arrays are (4, N): rows w, x, y, z (Hamilton convention,
q_B^A rotating B-frame vectors into A), one contiguous row per component, because numpy's
elementwise passes are twice as fast on contiguous rows as on interleaved columns.
"""

from __future__ import annotations

import numpy as np

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


def quat_multiply(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product p * q of quaternion arrays (4, ...), broadcast (either may be (4,)).

    Each component is accumulated in place in its row of the result, term by term in the
    order of the formula (the same arithmetic as the plain expression, without its
    temporaries).
    """
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    out = np.empty((4, *np.broadcast_shapes(np.shape(pw), np.shape(qw))))
    rows = out.reshape(4, -1) if out.ndim == 1 else out  # rows that can be written into
    tmp = np.empty(rows.shape[1:])
    for r, first, terms in (
        (rows[0], (pw, qw), ((-1, px, qx), (-1, py, qy), (-1, pz, qz))),
        (rows[1], (pw, qx), ((1, px, qw), (1, py, qz), (-1, pz, qy))),
        (rows[2], (pw, qy), ((-1, px, qz), (1, py, qw), (1, pz, qx))),
        (rows[3], (pw, qz), ((1, px, qy), (-1, py, qx), (1, pz, qw))),
    ):
        np.multiply(*first, out=r)
        for sign, a, b in terms:
            np.multiply(a, b, out=tmp)
            if sign > 0:
                r += tmp
            else:
                r -= tmp
    return out


def quat_from_rotvec(phi: np.ndarray) -> np.ndarray:
    """Unit quaternions (4, N) of rotation vectors (N, 3), exact for small angles."""
    phi = np.asarray(phi, dtype=float)
    th2 = phi[:, 0] ** 2 + phi[:, 1] ** 2 + phi[:, 2] ** 2
    if th2.size and float(th2.max()) < 1e-6:
        # Below 1e-3 rad the series to th^4 is exact to rounding: no sin, cos or sqrt.
        s = 0.5 - th2 / 48.0 + th2 * th2 / 3840.0  # sin(th/2)/th
        c = 1.0 - th2 / 8.0 + th2 * th2 / 384.0  # cos(th/2)
    else:
        th = np.sqrt(th2)
        small = th2 < 1e-8
        safe = np.where(small, 1.0, th)
        s = np.where(small, 0.5 - th2 / 48.0, np.sin(0.5 * safe) / safe)
        c = np.where(small, 1.0 - th2 / 8.0, np.cos(0.5 * safe))
    out = np.empty((4, phi.shape[0]))
    out[0] = c
    out[1:] = s * phi.T
    return out


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) of unit quaternions (4, N) (or (3, 3) of a (4,))."""
    w, x, y, z = q
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    out = np.empty((*np.shape(w), 3, 3))
    out[..., 0, 0] = 1 - 2 * (yy + zz)
    out[..., 0, 1] = 2 * (xy - wz)
    out[..., 0, 2] = 2 * (xz + wy)
    out[..., 1, 0] = 2 * (xy + wz)
    out[..., 1, 1] = 1 - 2 * (xx + zz)
    out[..., 1, 2] = 2 * (yz - wx)
    out[..., 2, 0] = 2 * (xz - wy)
    out[..., 2, 1] = 2 * (yz + wx)
    out[..., 2, 2] = 1 - 2 * (xx + yy)
    return out


def prefix_product(q: np.ndarray, block: int = 16) -> np.ndarray:
    """Ordered prefix products q_0, q_0 q_1, ..., q_0 ... q_n-1 of quaternions (4, n).

    Blocked scan: the products inside `block`-long blocks run in lock step over all blocks
    (one vectorised product per position), then each block is premultiplied by the product
    of all blocks before it (itself a prefix product, recursively), all blocks and
    positions in one vectorised product.
    """
    n = q.shape[1]
    if n <= block:
        out = q.copy()
        for j in range(1, n):
            out[:, j] = quat_multiply(out[:, j - 1], q[:, j])
        return out
    nb = -(-n // block)
    full = n // block
    # acc[:, j, b] is element j of block b: position-major so each step is contiguous; the
    # last block is padded with identities.
    acc = np.empty((4, block, nb))
    acc[:, :, :full] = q[:, : full * block].reshape(4, full, block).transpose(0, 2, 1)
    if full < nb:
        rest = n - full * block
        acc[:, :rest, full] = q[:, full * block :]
        acc[:, rest:, full] = IDENTITY[:, None]
    for j in range(1, block):
        acc[:, j] = quat_multiply(acc[:, j - 1], acc[:, j])
    totals = prefix_product(np.ascontiguousarray(acc[:, -1]), block)  # blocks 0..b
    acc[:, :, 1:] = quat_multiply(totals[:, None, :-1], acc[:, :, 1:])
    return acc.transpose(0, 2, 1).reshape(4, nb * block)[:, :n]


def coning_corrected(dtheta: np.ndarray) -> np.ndarray:
    """phi_k = dtheta_k + (dtheta_k-1 x dtheta_k) / 12, the classic two-sample coning term."""
    phi = dtheta.copy()
    if dtheta.shape[0] > 1:
        phi[1:] += np.cross(dtheta[:-1], dtheta[1:]) / 12.0
    return phi


class Attitude:
    """C_B^BStrt of one sequence (eq. [2]) from compensated angle increments.

    dtheta : (N, 3) rad, increment k covering (t[k-1], t[k]]; the attitude is the identity
    at t0, the start of the first increment.  t : (N,) s.  w_ie_bstrt : (3,) rad/s.
    The inertial product runs over every sample; the earth-rate rotation is applied only
    where an attitude is asked for.
    """

    def __init__(self, dtheta: np.ndarray, t: np.ndarray, t0: float, w_ie_bstrt: np.ndarray,
                 coning: bool = False) -> None:
        phi = coning_corrected(dtheta) if coning else dtheta
        self._q_bi = prefix_product(quat_from_rotvec(phi))
        self._t = t
        self._t0 = t0
        self._w = np.asarray(w_ie_bstrt, dtype=float)

    def _earth(self, tau: np.ndarray) -> np.ndarray:
        rate = float(np.linalg.norm(self._w))
        half = -0.5 * rate * tau  # Exp(-(w_ie x) tau)
        out = np.empty((4, tau.size))
        out[0] = np.cos(half)
        out[1:] = (self._w / rate if rate > 0 else np.zeros(3))[:, None] * np.sin(half)
        return out

    def at_ends(self, idx: np.ndarray | slice) -> np.ndarray:
        """q_B^BStrt (4, len(idx)) at the end of increments idx (indices or a slice)."""
        if not isinstance(idx, slice):
            idx = np.asarray(idx)
        return quat_multiply(self._earth(self._t[idx] - self._t0), self._q_bi[:, idx])

    def at_middles(self, idx: np.ndarray) -> np.ndarray:
        """q_B^BStrt (4, len(idx)) at the middle of increments idx: the normalised sum of
        the attitudes at its ends (the slerp midpoint), used to rotate that increment's
        velocity into the start frame."""
        idx = np.asarray(idx)
        if idx.size and idx[-1] - idx[0] + 1 == idx.size:  # a contiguous window
            lo = int(idx[0])
            ends = self.at_ends(slice(max(lo - 1, 0), int(idx[-1]) + 1))
            if lo == 0:
                ends = np.hstack([IDENTITY[:, None], ends])
            start, end = ends[:, :-1], ends[:, 1:]
        else:
            end = self.at_ends(idx)
            start = self.at_ends(np.maximum(idx - 1, 0))
            start[:, idx == 0] = IDENTITY[:, None]
        mid = start + end
        return mid / np.sqrt((mid * mid).sum(axis=0))

    def matrices_at_middles(self, idx: np.ndarray) -> np.ndarray:
        """C_B^BStrt (len(idx), 3, 3) at the middle of increments idx."""
        return quat_to_matrix(self.at_middles(idx))

    def matrix_at_end(self, k: int) -> np.ndarray:
        """C_B^BStrt (3, 3) at the end of increment k."""
        return quat_to_matrix(self.at_ends(np.array([k]))[:, 0])
