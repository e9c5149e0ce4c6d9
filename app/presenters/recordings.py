"""Raw data of a stored run for the pages' plots (the run itself is read by
station.store.stored_run, the one reader of stored raw data)."""

from __future__ import annotations

import base64
import hashlib

import numpy as np


def decimated_rates(
    t: np.ndarray, dtheta: np.ndarray, dv: np.ndarray, max_points: int = 1500
) -> dict[str, list]:
    """Angular rate (deg/s) and specific force (m/s^2) averaged over blocks, at most
    `max_points` per series: block means keep the signal's level, unlike picking every
    k-th sample, which would alias the noise."""
    n = len(t)
    if n < 2:
        return {"t": [], "gyro": [[], [], []], "accel": [[], [], []]}
    dt = np.diff(t, prepend=t[0] - np.median(np.diff(t)))
    k = max(1, int(np.ceil(n / max_points)))
    m = n // k
    if m == 0:
        k, m = 1, n
    sl = slice(0, m * k)
    tb = t[sl].reshape(m, k)[:, -1]
    dtb = dt[sl].reshape(m, k).sum(axis=1)
    rate = np.degrees(dtheta[sl].reshape(m, k, 3).sum(axis=1) / dtb[:, None])
    force = dv[sl].reshape(m, k, 3).sum(axis=1) / dtb[:, None]
    return {
        "t": np.round(tb - t[0], 4).tolist(),
        "gyro": [np.round(rate[:, i], 6).tolist() for i in range(3)],
        "accel": [np.round(force[:, i], 6).tolist() for i in range(3)],
    }


def digest_header(body: bytes) -> dict[str, str]:
    """`Repr-Digest` (RFC 9530) of a downloaded file: the SHA-256 the certificate names."""
    sha = base64.b64encode(hashlib.sha256(body).digest()).decode("ascii")
    return {"Repr-Digest": f"sha-256=:{sha}:"}
