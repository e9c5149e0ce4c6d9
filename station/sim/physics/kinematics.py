"""Exact true increments of an IMU on the fixture (docs/srt-math.md sections 2 and 4).

C_B^I(t) = C_E^I(t) C_NED^E C_F^NED C_B^F(t). Over one increment (t0, t1]:

    C_B^I(t0)^T C_B^I(t1) = C_B^F(t0)^T Exp((w_IE^F x)(t1 - t0)) C_B^F(t1)

because C_E^I(t0)^T C_E^I(t1) is the earth turn Exp((w_IE^E x) dt). dtheta_true is the
rotation vector of that product, from closed-form fixture angles (no rate integration).
dv_true integrates the body-frame specific force f^B = -g C_B^F(t)^T z_F (the fixture
frame shares `down` with NED) by Gauss-Legendre quadrature inside each increment.
"""

from __future__ import annotations

import numpy as np

from station.sim.physics.fixture_model import FixtureTruth
from station.srt.earth import EARTH_RATE, Site
from station.srt.rotation import axis_angle, exp_so3

_GL_X, _GL_W = np.polynomial.legendre.leggauss(3)


def log_rotation(c: np.ndarray) -> np.ndarray:
    """Rotation vector (..., 3) of rotation matrices (..., 3, 3) with angles below pi.

    atan2 of sine and cosine parts keeps full relative precision for tiny angles, where
    arccos of the trace would not.
    """
    w = 0.5 * np.stack(
        [c[..., 2, 1] - c[..., 1, 2], c[..., 0, 2] - c[..., 2, 0], c[..., 1, 0] - c[..., 0, 1]],
        axis=-1,
    )
    s = np.sqrt(np.einsum("...i,...i->...", w, w))  # sin(theta)
    cth = 0.5 * (np.trace(c, axis1=-2, axis2=-1) - 1.0)  # cos(theta)
    th = np.arctan2(s, cth)
    small = th < 1e-4
    th2 = th * th
    f = np.where(small, 1.0 + th2 / 6.0 + 7.0 * th2 * th2 / 360.0, th / np.where(small, 1.0, s))
    return f[..., None] * w


def c_ned_e(latitude_deg: float) -> np.ndarray:
    """C_NED^E at longitude 0: columns are north, east, down in earth-fixed axes."""
    lat = np.deg2rad(latitude_deg)
    sl, cl = np.sin(lat), np.cos(lat)
    return np.array([[-sl, 0.0, -cl], [0.0, 1.0, 0.0], [cl, 0.0, -sl]])


def earth_rate_f(site: Site, fixture: FixtureTruth) -> np.ndarray:
    """w_IE^F = C_NED^F w_IE^NED, shape (3,), rad/s."""
    return fixture.c_f_ned.T @ site.earth_rate_ned()


def c_b_i(site: Site, fixture: FixtureTruth, t: np.ndarray) -> np.ndarray:
    """True C_B^I(t), shape (N, 3, 3), with I = E at t = 0."""
    t = np.asarray(t, dtype=float)
    c_e_i = axis_angle(np.array([0.0, 0.0, 1.0]), EARTH_RATE * t)
    return c_e_i @ (c_ned_e(site.latitude_deg) @ fixture.c_f_ned) @ fixture.c_b_f(t)


def true_increments(
    site: Site, fixture: FixtureTruth, times: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Exact dtheta (rad) and dv (m/s), shapes (N, 3), over (times[k], times[k+1]].

    times : (N + 1,) s, increasing.
    """
    times = np.asarray(times, dtype=float)
    c = fixture.c_b_f(times)
    dt = np.diff(times)
    w_f = earth_rate_f(site, fixture)
    earth_turn = exp_so3(w_f[None, :] * dt[:, None])  # Exp((w_IE^F x) dt), (N, 3, 3)
    rel = np.swapaxes(c[:-1], -1, -2) @ earth_turn @ c[1:]
    dtheta = log_rotation(rel)

    dv = _specific_force_integral(site.g, fixture, times[:-1], times[1:])
    # The fixture acceleration jumps at motion breakpoints, where the integrand is not
    # smooth: integrate the few increments that contain one piecewise, so dv stays exact.
    bps = np.concatenate([fixture.inner.breakpoints(), fixture.outer.breakpoints()])
    bps = np.unique(bps[(bps > times[0]) & (bps < times[-1])])
    if len(bps):
        k = np.searchsorted(times, bps, side="left") - 1
        inside = times[k] < bps  # a breakpoint on a sample time needs no split
        for kk in np.unique(k[inside]):
            edges = np.concatenate([[times[kk]], bps[k == kk], [times[kk + 1]]])
            dv[kk] = _specific_force_integral(site.g, fixture, edges[:-1], edges[1:]).sum(axis=0)
    return dtheta, dv


def _specific_force_integral(
    g: float, fixture: FixtureTruth, t0: np.ndarray, t1: np.ndarray
) -> np.ndarray:
    """Integral of f^B = -g C_B^F(t)^T z_F over each (t0, t1], shape (N, 3), m/s.

    Three-point Gauss-Legendre: exact to rounding for the smooth motion inside a segment.
    """
    half = 0.5 * (t1 - t0)
    mid = t0 + half
    nodes = mid[:, None] + half[:, None] * _GL_X[None, :]  # (N, 3 nodes)
    c_nodes = fixture.c_b_f(nodes.reshape(-1)).reshape(len(t0), len(_GL_X), 3, 3)
    down_b = c_nodes[:, :, 2, :]  # C_B^F^T z_F = third row of C_B^F
    return -g * np.einsum("j,njk->nk", _GL_W, down_b) * half[:, None]
