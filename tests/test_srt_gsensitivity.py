"""Gyro g-sensitivity (issue 10 item 3) against data built here, not by our simulator.

The increments of a unit on a perfect fixture are written out in closed form from the
kinematics of docs/srt-math.md section 2 with their own quaternion algebra: constant-rate
turns about IMU axes, dwells, earth rate, the specific force integrated exactly over each
increment, then sensor errors applied as the error model defines them (gyro output
+= G dv). A mistake shared by the station's simulator and its processing cannot hide here.
"""

from __future__ import annotations

import numpy as np
import pytest

from station.srt.compensation import CoefficientSet
from station.srt.earth import EARTH_RATE, Site
from station.srt.params import ALL_NAMES, DEG_H_G, G_NAMES, GROUP_OF, PARAM_NAMES
from station.srt.pipeline import ProcessingOptions, SequenceData, process
from station.srt.sequences import SEQUENCES, TABLE1_ORDER

SITE = Site(45.0, 0.0, 30.0, 9.80665)
DT = 0.01  # s
RATE = np.deg2rad(30.0)  # rad/s
WINDOW, DWELL = 5.0, 1.0  # s


def _qmul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    pw, px, py, pz = np.moveaxis(p, -1, 0)
    qw, qx, qy, qz = np.moveaxis(q, -1, 0)
    return np.stack([pw * qw - px * qx - py * qy - pz * qz, pw * qx + px * qw + py * qz - pz * qy,
                     pw * qy - px * qz + py * qw + pz * qx, pw * qz + px * qy - py * qx + pz * qw],
                    axis=-1)


def _qexp(v: np.ndarray) -> np.ndarray:
    """Unit quaternion of rotation vectors v (..., 3)."""
    th = np.linalg.norm(v, axis=-1, keepdims=True)
    s = np.where(th > 0, np.sin(th / 2) / np.where(th > 0, th, 1.0), 0.5)
    return np.concatenate([np.cos(th / 2), s * v], axis=-1)


def _qconj(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def _qlog(q: np.ndarray) -> np.ndarray:
    v = q[..., 1:] * np.sign(q[..., :1])
    w = np.abs(q[..., :1])
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return 2.0 * np.arctan2(n, w) * v / np.where(n > 0, n, 1.0)


def _qmat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _axis(i: int) -> np.ndarray:
    return np.eye(3)[i]


def true_increments(seq_id: str, t0: float) -> tuple[np.ndarray, ...]:
    """t, dtheta, dv of a perfect IMU through Table 1 sequence `seq_id`, and the windows.

    Start attitude C_B^NED = Rz(heading) Ry(outer) Rz(inner); each turn at constant rate
    about its IMU axis, a dwell after each, a window before and after.
    """
    seq = SEQUENCES[seq_id]
    q0 = _qmul(_qmul(_qexp(np.radians(SITE.fixture_heading_deg) * _axis(2)),
                     _qexp(np.radians(seq.outer_deg) * _axis(1))),
               _qexp(np.radians(seq.inner_deg) * _axis(2)))
    lat = np.radians(SITE.latitude_deg)
    w_n = EARTH_RATE * np.array([np.cos(lat), 0.0, -np.sin(lat)])
    f_n = np.array([0.0, 0.0, -SITE.g])
    segments = [(None, WINDOW)]  # (turn rate vector in B or None, duration)
    for r in seq.rotations:
        segments.append((np.sign(r.theta) * RATE * _axis(r.axis), abs(r.theta) / RATE))
        segments.append((None, DWELL))
    segments.append((None, WINDOW))
    dth, dv = [], []
    q = q0
    for rate, dur in segments:
        n = round(dur / DT)
        k = np.arange(n + 1)
        if rate is None:
            qs = np.repeat(q[None], n + 1, axis=0)
        else:
            qs = _qmul(np.repeat(q[None], n + 1, axis=0), _qexp(np.outer(k * DT, rate)))
        # body turn relative to inertial: q_a^-1 (x) Exp(w_N dt) (x) q_b
        qe = _qexp(w_n * DT)
        rel = _qmul(_qmul(_qconj(qs[:-1]), np.repeat(qe[None], n, axis=0)), qs[1:])
        dth.append(_qlog(rel))
        c_start = _qmat(q)
        if rate is None:
            dv.append(np.repeat((c_start.T @ f_n)[None] * DT, n, axis=0))
        else:
            beta = float(np.linalg.norm(rate))
            u = rate / beta
            ux = np.array([[0, -u[2], u[1]], [u[2], 0, -u[0]], [-u[1], u[0], 0]])
            sa, sb = k[:-1] * DT, k[1:] * DT
            # integral of Exp(-beta s u x) ds over (sa, sb], exact
            integ = (DT * np.eye(3)[None]
                     + ((np.cos(beta * sb) - np.cos(beta * sa)) / beta)[:, None, None] * ux
                     + (DT - (np.sin(beta * sb) - np.sin(beta * sa)) / beta)[:, None, None]
                     * (ux @ ux))
            dv.append(integ @ (c_start.T @ f_n))
        q = qs[-1]
    dtheta = np.concatenate(dth)
    dvel = np.concatenate(dv)
    t = t0 + DT * np.arange(1, dtheta.shape[0] + 1)
    return t, dtheta, dvel, (t0, t0 + WINDOW), (t[-1] - WINDOW, t[-1])


def _errors(rng: np.random.Generator) -> dict[str, float]:
    e = {n: float(rng.normal(0.0, 1e-3 * 9.80665 if n in ("lx", "ly", "lz") else 1e-4))
         for n in PARAM_NAMES}
    e.update({n: float(rng.normal(0.0, 5.0)) * DEG_H_G for n in G_NAMES})
    return e


def _distort(e: dict[str, float], dtheta: np.ndarray, dv: np.ndarray,
             bias: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The error model of docs/srt-math.md section 5 and eq. [15], written out here."""
    k = np.diag([e["kxx"], e["kyy"], e["kzz"]])
    k[0, 1] = k[1, 0] = e["nxy"] / 2
    k[1, 2] = k[2, 1] = e["nyz"] / 2
    k[2, 0] = k[0, 2] = e["nzx"] / 2
    ka = np.array([e["kxxx"], e["kyyy"], e["kzzz"]])
    lm = np.array([[e["lxx"], e["mxy"], e["mxz"]], [e["myx"], e["lyy"], e["myz"]],
                   [e["mzx"], e["mzy"], e["lzz"]]])
    la = np.array([e["lxxx"], e["lyyy"], e["lzzz"]])
    g = np.array([e[n] for n in G_NAMES]).reshape(3, 3)
    raw_th = dtheta + dtheta @ k.T + ka * np.abs(dtheta) + bias * DT + dv @ g.T
    raw_dv = dv + dv @ lm.T + la * np.abs(dv) + np.array([e["lx"], e["ly"], e["lz"]]) * DT
    return raw_th, raw_dv


@pytest.fixture(scope="module")
def run() -> tuple[list[SequenceData], dict[str, float]]:
    rng = np.random.default_rng(11)
    e = _errors(rng)
    bias = np.radians([2.0, -3.0, 4.0]) / 3600.0
    data, t0 = [], 0.0
    for i, sid in enumerate(TABLE1_ORDER):
        t, dth, dv, sw, ew = true_increments(sid, t0)
        raw_th, raw_dv = _distort(e, dth, dv, bias)
        data.append(SequenceData(f"s{i}", SEQUENCES[sid], t, raw_th, raw_dv, sw, ew, 30.0))
        t0 = t[-1] + 5.0  # the fixture moves between sequences
    return data, e


def _display(res, e: dict[str, float]) -> tuple[np.ndarray, np.ndarray, list[str]]:
    names = list(res.errors)
    scale = np.array([GROUP_OF[n].display_scale for n in names])
    err = (np.array([res.errors[n] for n in names]) - np.array([e[n] for n in names])) / scale
    sig = np.array([res.sigma[n] for n in names]) / scale
    return err, sig, names


def test_estimated_g_sensitivity_recovers_independent_data(run) -> None:
    data, e = run
    res = process(data, SITE, ProcessingOptions(g_sensitivity=True))
    assert res.converged, res.stop_reason
    assert set(res.errors) == set(ALL_NAMES) and not res.fixed
    err, sig, names = _display(res, e)
    for n, d, s in zip(names, err, sig, strict=True):
        limit = 0.05 if n in G_NAMES else max(2.0, 3.0 * s)  # deg/h/g; ppm, urad, ug
        assert abs(d) <= limit, f"{n}: error {d:.4f}, sigma {s:.4f}"
    # The coefficient set carries G and its compensation removes it from the raw data.
    assert res.coefficients.has_g_sensitivity
    g = np.array([e[n] for n in G_NAMES]).reshape(3, 3)
    np.testing.assert_allclose(res.coefficients.g_sensitivity, g, atol=0.05 * DEG_H_G)


def test_unmodelled_g_sensitivity_widens_the_sigma(run) -> None:
    data, e = run
    res = process(data, SITE, ProcessingOptions())
    assert "gxx" not in res.errors
    err, sig, _ = _display(res, e)
    assert not res.consistent and res.sigma_scale > 1.0
    assert float(np.sqrt(np.mean((err / sig) ** 2))) <= 1.6


def test_coefficient_set_round_trips_g_sensitivity() -> None:
    rng = np.random.default_rng(3)
    e = {n: float(rng.normal(0, 1e-3)) for n in PARAM_NAMES}
    e.update({n: float(rng.normal(0, 20.0)) * DEG_H_G for n in G_NAMES})
    c = CoefficientSet.from_errors(e, np.array([1e-5, -2e-5, 3e-5]))
    true_th, true_dv = rng.normal(0, 1e-2, (500, 3)), rng.normal(0, 0.1, (500, 3))
    raw = c.distort(true_th, true_dv, 0.01)
    back = c.apply(*raw, 0.01)
    np.testing.assert_allclose(back[0], true_th, atol=1e-16)
    np.testing.assert_allclose(back[1], true_dv, atol=1e-16)
    again = CoefficientSet.from_dict(c.as_dict())
    np.testing.assert_array_equal(again.g_sensitivity, c.g_sensitivity)
    assert again.errors(g_sensitivity=True) == pytest.approx(e, abs=1e-15)
    # A set without G reads and writes as before.
    plain = CoefficientSet.from_errors({"kxx": 1e-4})
    assert "g_sensitivity" not in plain.as_dict()
    with pytest.raises(ValueError, match="g_sensitivity"):
        CoefficientSet.from_dict({**plain.as_dict(), "g_sensitivity": [[1, 2], [3, 4]]})


def test_update_composes_g_sensitivity_as_the_bias() -> None:
    """G_new = G_old + M_old dG (eq. [16]): compensating with the old set and then removing
    the residual dG found on that data equals compensating with the new set (exactly: the
    scale-factor update is exact only to first order, through the symmetric MARS form)."""
    rng = np.random.default_rng(5)
    old = CoefficientSet.from_errors({"kxx": 2e-3, "nxy": 1e-3, "gxz": 30 * DEG_H_G})
    d = np.zeros(len(ALL_NAMES))
    d[ALL_NAMES.index("gyx")] = 10 * DEG_H_G
    new = old.updated(d, np.zeros(3))
    raw_th, raw_dv = rng.normal(0, 1e-2, (200, 3)), rng.normal(0, 0.1, (200, 3))
    th_old, dv_old = old.apply(raw_th, raw_dv, 0.01)
    step = CoefficientSet.from_errors(dict(zip(ALL_NAMES, d, strict=True)))
    th_two, _ = step.apply(th_old, dv_old, 0.01)
    th_new, _ = new.apply(raw_th, raw_dv, 0.01)
    np.testing.assert_allclose(th_two, th_new, atol=1e-15)
