"""The 24 SRT error parameters and the optional gyro g-sensitivity: names, groups, units
and their error matrices.

docs/srt-math.md section 5, equations [6]-[11]. B is the MARS frame, so the gyro
misalignment matrix is symmetric: k_ij = k_ji = nu_ij / 2 [10]; the accelerometer
misalignments relative to MARS are l_ij = mu_ij [11]. The gyro g-sensitivity G (9
parameters `gxx` ... `gzz`, row = gyro axis, column = specific-force axis, rad/s per m/s^2)
adds G f to the gyro output (docs/srt-math-extensions.md eq. [15]).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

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

#: The gyro g-sensitivity matrix G, row-major: g<gyro axis><specific-force axis> [15].
G_NAMES: tuple[str, ...] = ("gxx", "gxy", "gxz", "gyx", "gyy", "gyz", "gzx", "gzy", "gzz")
#: The 24 SRT parameters followed by the 9 g-sensitivities: the estimated vector when the
#: g-sensitivity group is switched on (its first 24 entries are always PARAM_NAMES).
ALL_NAMES: tuple[str, ...] = PARAM_NAMES + G_NAMES

#: rad/s per m/s^2 of one deg/h/g: (pi / 180) / 3600 / G0.
DEG_H_G = np.pi / 180.0 / 3600.0 / G0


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

#: The optional gyro g-sensitivity group (not among GROUPS, which are the 24 of Table 1).
GSENS_GROUP = ParamGroup("gyro_gsens", "gyro g-sensitivity", G_NAMES, "rad/s/(m/s^2)",
                         "deg/h/g", DEG_H_G)
ALL_GROUPS: tuple[ParamGroup, ...] = (*GROUPS, GSENS_GROUP)

GROUP_OF: dict[str, ParamGroup] = {n: g for g in ALL_GROUPS for n in g.names}

#: Per-parameter scale that turns an SI value into ppm / micro-radian / micro-g.
DISPLAY_SCALE = np.array([GROUP_OF[n].display_scale for n in PARAM_NAMES])


def names_for(g_sensitivity: bool) -> tuple[str, ...]:
    """The estimated parameter names: PARAM_NAMES, plus G_NAMES when g_sensitivity."""
    return ALL_NAMES if g_sensitivity else PARAM_NAMES

_AXES = "xyz"


def vector_from_dict(errors: Mapping[str, float] | None,
                     names: tuple[str, ...] = PARAM_NAMES) -> np.ndarray:
    """Parameter vector, shape (len(names),), in `names` order (default the 24
    PARAM_NAMES; ALL_NAMES adds the g-sensitivities); missing names are zero.

    Raises ValueError naming any unknown parameter.
    """
    x = np.zeros(len(names))
    if not errors:
        return x
    index = {n: i for i, n in enumerate(names)}
    unknown = [k for k in errors if k not in index]
    if unknown:
        raise ValueError(
            f"unknown SRT parameter(s) {', '.join(sorted(unknown))}; "
            f"known names are {' '.join(names)}"
        )
    for name, value in errors.items():
        x[index[name]] = float(value)
    return x


def dict_from_vector(x: np.ndarray) -> dict[str, float]:
    """Inverse of vector_from_dict: {name: float} in PARAM_NAMES order (ALL_NAMES order for
    a vector of 33)."""
    x = np.asarray(x, dtype=float)
    names = ALL_NAMES if x.size == len(ALL_NAMES) else PARAM_NAMES
    return {name: float(v) for name, v in zip(names, x, strict=True)}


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
    g_sens: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))  # (3, 3) [15]

    @classmethod
    def from_vector(cls, x: np.ndarray) -> ErrorMatrices:
        """From a vector of the 24 PARAM_NAMES, or of the 33 ALL_NAMES (with G)."""
        x = np.asarray(x, dtype=float)
        if x.size not in (N_PARAMS, len(ALL_NAMES)):
            raise ValueError(f"a parameter vector has {N_PARAMS} or {len(ALL_NAMES)} "
                             f"entries, not {x.size}")
        p = {name: x[i] for i, name in enumerate(ALL_NAMES[: x.size])}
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
            g_sens=(x[N_PARAMS:].reshape(3, 3).copy() if x.size > N_PARAMS
                    else np.zeros((3, 3))),
        )

    @classmethod
    def from_dict(cls, errors: Mapping[str, float] | None) -> ErrorMatrices:
        """From {name: value}; g-sensitivity names are accepted too."""
        return cls.from_vector(vector_from_dict(errors, ALL_NAMES))
