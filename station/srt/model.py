"""The linear SRT error model, equations [3]-[5] of docs/srt-math.md section 6.

`predict` gives the measurements a sequence would show for given sensor errors; because
the model is linear in the 24 parameters, `sensitivity` builds the measurement-to-parameter
matrix column by column; which parameters a set of sequences cannot separate is decided
from it in station.srt.observability (docs/srt-math-extensions.md [21]).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from station.srt.params import N_PARAMS, ErrorMatrices, vector_from_dict
from station.srt.rotation import skew
from station.srt.sequences import Sequence


@dataclass(frozen=True)
class Measurement:
    """The measurements of one sequence (eq. [5]).

    dA_H : shape (3,), m/s^2, components along B_Strt x, y, z (horizontal part only).
    down_start, down_end : m/s^2, the start and end down measurements.
    """

    dA_H: np.ndarray
    down_start: float
    down_end: float


def horizontal_axes(u_down: np.ndarray) -> np.ndarray:
    """Two unit vectors, shape (2, 3), spanning the plane normal to `u_down` in B_Strt.

    When down lies along an IMU axis (every Table 1 sequence), these are the other two
    IMU axes in x, y, z order, so the measurement components are the "components along the
    two B_Strt axes that are nominally horizontal" of docs/srt-math.md section 4.
    """
    u = np.asarray(u_down, dtype=float)
    u = u / np.linalg.norm(u)
    k = int(np.argmax(np.abs(u)))
    if abs(abs(u[k]) - 1.0) < 1e-9:
        return np.eye(3)[[i for i in range(3) if i != k]]
    # General orientation: Gram-Schmidt from the two axes least aligned with down.
    axes = []
    for i in [i for i in range(3) if i != k]:
        e = np.eye(3)[i]
        e = e - (e @ u) * u
        for a in axes:
            e = e - (e @ a) * a
        axes.append(e / np.linalg.norm(e))
    return np.array(axes)


def attitude_error(seq: Sequence, em: ErrorMatrices) -> np.ndarray:
    """phi_End^BStrt of eq. [3], shape (3,), rad: the attitude error the gyro errors leave."""
    frames = seq.rotation_frames()
    phi = np.zeros(3)
    for c_i, r in zip(frames[:-1], seq.rotations, strict=True):
        u, th = r.u, r.theta
        scale = (em.k_lin + em.k_asym * np.sign(th)) @ u * th
        mis = (np.eye(3) * np.sin(th) + (1.0 - np.cos(th)) * skew(u)) @ em.k_mis @ u
        phi += c_i @ (scale + mis)
    return phi


def _accel_error(em: ErrorMatrices, u_down: np.ndarray, g: float) -> np.ndarray:
    """dA_SF of eq. [4] for one stationary orientation, shape (3,), m/s^2."""
    lam = np.diag(-np.sign(np.round(u_down, 12)))  # signs of the true specific force
    return -g * (em.l_lin + em.l_mis + em.l_asym @ lam) @ u_down + em.l_bias


def predict_matrices(
    seq: Sequence, em: ErrorMatrices, g: float, u_down: np.ndarray | None = None
) -> Measurement:
    """`predict` for prebuilt error matrices (see `predict`)."""
    u_s = seq.u_down_start() if u_down is None else np.asarray(u_down, dtype=float)
    c_end = seq.c_end_start()
    u_e = c_end.T @ u_s
    phi = attitude_error(seq, em)  # eq. [3]
    da_s = _accel_error(em, u_s, g)  # eq. [4]
    da_e = _accel_error(em, u_e, g)
    diff = c_end @ da_e - da_s
    horiz = diff - (u_s @ diff) * u_s
    dA_H = g * np.cross(u_s, phi) + horiz  # eq. [5]
    return Measurement(dA_H=dA_H, down_start=float(u_s @ da_s), down_end=float(u_e @ da_e))


def predict(
    seq: Sequence, errors: Mapping[str, float] | None = None, g: float = 9.80665
) -> Measurement:
    """Measurements of sequence `seq` for the given sensor errors (eqs. [3]-[5]).

    Parameters
    ----------
    seq : a Sequence (e.g. ``SEQUENCES["7"]``).
    errors : {parameter name: value}, SI units (docs/srt-math.md section 5); missing are zero.
    g : plumb-bob gravity, m/s^2.
    """
    # The g-sensitivities are not part of this timing-free model (their effect depends on
    # how long each turn takes): vector_from_dict rejects their names here.
    return predict_matrices(seq, ErrorMatrices.from_vector(vector_from_dict(errors)), g)


def measurement_vector(m: Measurement, u_down: np.ndarray) -> np.ndarray:
    """The four numbers of a sequence, shape (4,): dA_H along the two horizontal axes
    (`horizontal_axes`), then down_start and down_end."""
    h = horizontal_axes(u_down)
    return np.array([h[0] @ m.dA_H, h[1] @ m.dA_H, m.down_start, m.down_end])


def sequence_sensitivity(
    seq: Sequence, g: float, u_down: np.ndarray | None = None
) -> np.ndarray:
    """d(measurement_vector)/d(parameters), shape (4, 24), column j for parameter j."""
    u = seq.u_down_start() if u_down is None else np.asarray(u_down, dtype=float)
    cols = []
    for j in range(N_PARAMS):
        x = np.zeros(N_PARAMS)
        x[j] = 1.0
        m = predict_matrices(seq, ErrorMatrices.from_vector(x), g, u)
        cols.append(measurement_vector(m, u))
    return np.array(cols).T


def sensitivity(sequences: Iterable[Sequence], g: float) -> np.ndarray:
    """Stacked sensitivity matrix of several sequences, shape (4 n, 24) (eq. [5] stacked)."""
    return np.vstack([sequence_sensitivity(s, g) for s in sequences])
