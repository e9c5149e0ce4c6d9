"""Rotation matrices, skew matrices and the rotation-vector exponential.

Conventions: docs/srt-math.md section 2.

All functions accept stacked inputs: vectors of shape (..., 3), matrices of shape (..., 3, 3).
``C_A2^A1`` transforms a vector from frame A2 to frame A1.
"""

from __future__ import annotations

import numpy as np


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix (v x), shape (..., 3, 3), of v with shape (..., 3)."""
    v = np.asarray(v, dtype=float)
    out = np.zeros((*v.shape[:-1], 3, 3))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


def axis_angle(u: np.ndarray, theta: float | np.ndarray) -> np.ndarray:
    """C = I + sin(theta) (u x) + (1 - cos(theta)) (u x)^2 for a unit axis u."""
    ux = skew(u)
    theta = np.asarray(theta, dtype=float)[..., None, None]
    return np.eye(3) + np.sin(theta) * ux + (1.0 - np.cos(theta)) * (ux @ ux)


def rot_y(angle: float) -> np.ndarray:
    return axis_angle(np.array([0.0, 1.0, 0.0]), angle)


def rot_z(angle: float) -> np.ndarray:
    return axis_angle(np.array([0.0, 0.0, 1.0]), angle)


def exp_so3(phi: np.ndarray) -> np.ndarray:
    """Exp((phi x)): rotation matrices (..., 3, 3) of rotation vectors (..., 3).

    Uses the Taylor series of sin(x)/x and (1-cos x)/x^2 for small angles, so it is
    exact to rounding for the micro-radian increments of a stationary IMU.
    """
    phi = np.asarray(phi, dtype=float)
    th2 = np.einsum("...i,...i->...", phi, phi)
    th = np.sqrt(th2)
    small = th2 < 1e-6
    safe = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th2 / 6.0 + th2 * th2 / 120.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - th2 / 24.0 + th2 * th2 / 720.0, (1.0 - np.cos(safe)) / (safe * safe))
    px = skew(phi)
    return np.eye(3) + a[..., None, None] * px + b[..., None, None] * (px @ px)


