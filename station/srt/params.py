"""The 24 SRT error parameters: names, groups, units and their error matrices.

SRT-MATH.md section 5, equations [6]-[11]. B is the MARS frame, so the gyro
misalignment matrix is symmetric: k_ij = k_ji = nu_ij / 2 [10]; the accelerometer
misalignments relative to MARS are l_ij = mu_ij [11].
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

#: Plumb-bob gravity used to express accelerometer biases in micro-g for tolerances.
G0 = 9.80665

PARAM_NAMES: tuple[str, ...] = (
    "kxx", "kyy", "kzz",
    "kxxx", "kyyy", "kzzz",
    "nxy", "nyz", "nzx",
    "lxx", "lyy", "lzz",
    "lxxx", "lyyy", "lzzz",
    "mxy", "mxz", "myx", "myz", "mzx", "mzy",
    "lx", "ly", "lz",
)  # fmt: skip

N_PARAMS = len(PARAM_NAMES)
INDEX: dict[str, int] = {name: i for i, name in enumerate(PARAM_NAMES)}


@dataclass(frozen=True)
class ParamGroup:
    key: str
    title: str
    names: tuple[str, ...]
    unit: str  # SI unit of the values
    display_unit: str  # unit used in tables and tolerances
    display_scale: float  # SI value / display_scale = display value


GROUPS: tuple[ParamGroup, ...] = (
    ParamGroup("gyro_scale", "gyro linear scale factor", ("kxx", "kyy", "kzz"), "1", "ppm", 1e-6),
    ParamGroup("gyro_asym", "gyro scale-factor asymmetry", ("kxxx", "kyyy", "kzzz"), "1", "ppm",
               1e-6),
    ParamGroup("gyro_orth", "gyro orthogonality", ("nxy", "nyz", "nzx"), "rad", "urad", 1e-6),
    ParamGroup("accel_scale", "accel linear scale factor", ("lxx", "lyy", "lzz"), "1", "ppm",
               1e-6),
    ParamGroup("accel_asym", "accel scale-factor asymmetry", ("lxxx", "lyyy", "lzzz"), "1", "ppm",
               1e-6),
    ParamGroup("accel_mis", "accel-to-gyro misalignment",
               ("mxy", "mxz", "myx", "myz", "mzx", "mzy"), "rad", "urad", 1e-6),
    ParamGroup("accel_bias", "accel bias", ("lx", "ly", "lz"), "m/s^2", "ug", 1e-6 * G0),
)  # fmt: skip

GROUP_OF: dict[str, ParamGroup] = {n: g for g in GROUPS for n in g.names}

#: Per-parameter scale that turns an SI value into ppm / micro-radian / micro-g.
DISPLAY_SCALE = np.array([GROUP_OF[n].display_scale for n in PARAM_NAMES])

_AXES = "xyz"


def vector_from_dict(errors: Mapping[str, float] | None) -> np.ndarray:
    """Parameter vector, shape (24,), in PARAM_NAMES order; missing names are zero.

    Raises ValueError naming any unknown parameter.
    """
    x = np.zeros(N_PARAMS)
    if not errors:
        return x
    unknown = [k for k in errors if k not in INDEX]
    if unknown:
        raise ValueError(
            f"unknown SRT parameter(s) {', '.join(sorted(unknown))}; "
            f"known names are {' '.join(PARAM_NAMES)}"
        )
    for name, value in errors.items():
        x[INDEX[name]] = float(value)
    return x


def dict_from_vector(x: np.ndarray) -> dict[str, float]:
    """Inverse of vector_from_dict: {name: float} in PARAM_NAMES order."""
    return {name: float(v) for name, v in zip(PARAM_NAMES, np.asarray(x, dtype=float), strict=True)}


@dataclass(frozen=True)
class ErrorMatrices:
    """The error matrices of equations [6]-[11] built from a parameter vector.

    gyro:  w_meas = (I + k_lin + k_mis + k_asym Sign(w)) w + K_Bias
    accel: a_meas = (I + l_lin + l_mis + l_asym Sign(a)) a + l_bias
    """

    k_lin: np.ndarray  # (3, 3) diagonal
    k_asym: np.ndarray  # (3, 3) diagonal
    k_mis: np.ndarray  # (3, 3) symmetric, zero diagonal, k_ij = nu_ij / 2
    l_lin: np.ndarray  # (3, 3) diagonal
    l_asym: np.ndarray  # (3, 3) diagonal
    l_mis: np.ndarray  # (3, 3) zero diagonal, l_ij = mu_ij
    l_bias: np.ndarray  # (3,) m/s^2

    @classmethod
    def from_vector(cls, x: np.ndarray) -> ErrorMatrices:
        x = np.asarray(x, dtype=float)
        p = {name: x[i] for i, name in enumerate(PARAM_NAMES)}
        k_mis = np.zeros((3, 3))
        for a, b in ("xy", "yz", "zx"):
            i, j = _AXES.index(a), _AXES.index(b)
            k_mis[i, j] = k_mis[j, i] = p[f"n{a}{b}"] / 2.0  # [10]
        l_mis = np.zeros((3, 3))
        for i, a in enumerate(_AXES):
            for j, b in enumerate(_AXES):
                if i != j:
                    l_mis[i, j] = p[f"m{a}{b}"]  # [11]
        return cls(
            k_lin=np.diag([p["kxx"], p["kyy"], p["kzz"]]),
            k_asym=np.diag([p["kxxx"], p["kyyy"], p["kzzz"]]),
            k_mis=k_mis,
            l_lin=np.diag([p["lxx"], p["lyy"], p["lzz"]]),
            l_asym=np.diag([p["lxxx"], p["lyyy"], p["lzzz"]]),
            l_mis=l_mis,
            l_bias=np.array([p["lx"], p["ly"], p["lz"]]),
        )

    @classmethod
    def from_dict(cls, errors: Mapping[str, float] | None) -> ErrorMatrices:
        return cls.from_vector(vector_from_dict(errors))
