"""Compensation coefficients and their update (docs/srt-math.md section 8).

Each sensor triad is described by raw = (M + diag(asym) Sign(x)) x + bias, with M = I + E
(scale factor on the diagonal, misalignment off it). Compensation applies the exact
inverse x = (M + diag(asym) Sign(x))^-1 (raw - bias), the sign taken from the compensated
value. After an SRT on compensated data finds residual errors dE, dA, db:

    M_new = M_old (I + dE),   asym_new = asym_old + diag(M_old) dA,   b_new = b_old + M_old db

(the dropped cross terms vanish as the iteration converges, so the fixed point is exact).

The optional gyro g-sensitivity G (docs/srt-math-extensions.md eq. [15]) adds G dv to the
raw angle increments, dv being the true velocity increment; compensation removes
G dv_c with dv_c the compensated accelerometer increment, and the update is
G_new = G_old + M_old dG [16], like the bias.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from station.srt.params import ALL_NAMES, PARAM_NAMES, ErrorMatrices, dict_from_vector

_AX = "xyz"


@dataclass(frozen=True)
class TriadCoefficients:
    """One triad's model. matrix: (3, 3) M = I + E; asym: (3,); bias: (3,) in SI rate units
    (rad/s for gyros, m/s^2 for accelerometers)."""

    matrix: np.ndarray = field(default_factory=lambda: np.eye(3))
    asym: np.ndarray = field(default_factory=lambda: np.zeros(3))
    bias: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def compensate(self, raw: np.ndarray, dt: np.ndarray | float) -> np.ndarray:
        """True increments (N, 3) from raw increments (N, 3) over intervals dt (N,) s."""
        if self.is_nominal:
            return raw
        y = raw - np.multiply.outer(np.asarray(dt, dtype=float), self.bias) if self.bias.any() \
            else raw
        minv_t = np.linalg.inv(self.matrix).T
        x = y @ minv_t
        if not np.any(self.asym):
            return x
        # The exact inverse, signs included: Sign(x) x = |x|, and x = M^-1 (y - diag(asym)
        # |x|) contracts by rho = |M^-1| max|asym| per pass whatever the signs, so n passes
        # with rho^n below rounding converge from the plain inverse. (Keeping the signs of
        # the plain inverse instead gets values near zero wrong when it has the wrong sign.)
        rho = float(np.linalg.norm(minv_t, 2) * np.max(np.abs(self.asym)))
        if rho >= 0.5:
            raise ValueError(f"scale-factor asymmetry {np.max(np.abs(self.asym)):.3g} is too "
                             "large to compensate")
        passes = int(np.ceil(np.log(1e-17) / np.log(rho))) if rho > 0 else 0
        # x = (y - asym |x|) M^-T, pass after pass in two buffers (no temporaries).
        buf = np.empty_like(x)
        for _ in range(passes):
            np.abs(x, out=buf)
            np.multiply(self.asym, buf, out=buf)
            np.subtract(y, buf, out=buf)
            np.matmul(buf, minv_t, out=x)
        return x

    @property
    def is_nominal(self) -> bool:
        """True for the identity model (no compensation at all)."""
        return (not self.bias.any() and not self.asym.any()
                and bool(np.array_equal(self.matrix, np.eye(3))))

    def distort(self, true: np.ndarray, dt: np.ndarray | float) -> np.ndarray:
        """The forward model: raw increments (N, 3) that the triad outputs for `true`."""
        s = np.where(true >= 0, 1.0, -1.0)
        return (true @ self.matrix.T + self.asym * s * true
                + np.multiply.outer(np.asarray(dt, dtype=float), self.bias))

    def updated(self, d_matrix: np.ndarray, d_asym: np.ndarray, d_bias: np.ndarray,
                symmetric: bool) -> TriadCoefficients:
        m = self.matrix @ (np.eye(3) + d_matrix)
        if symmetric:  # MARS frame: keep the gyro misalignment symmetric [10]
            off = 0.5 * (m + m.T)
            m = np.diag(np.diag(m)) + (off - np.diag(np.diag(off)))
        return TriadCoefficients(
            matrix=m,
            asym=self.asym + np.diag(self.matrix) * d_asym,
            bias=self.bias + self.matrix @ d_bias,
        )

    def as_dict(self) -> dict[str, Any]:
        return {"matrix": self.matrix.tolist(), "asym": self.asym.tolist(),
                "bias": self.bias.tolist()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], what: str) -> TriadCoefficients:
        try:
            m = np.array(d["matrix"], dtype=float)
            a = np.array(d.get("asym", [0.0, 0.0, 0.0]), dtype=float)
            b = np.array(d.get("bias", [0.0, 0.0, 0.0]), dtype=float)
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{what} coefficients: need 'matrix' (3x3), 'asym' and 'bias' "
                             f"(3 numbers each): {e}") from None
        if m.shape != (3, 3) or a.shape != (3,) or b.shape != (3,):
            raise ValueError(f"{what} coefficients: 'matrix' must be 3x3 and 'asym', 'bias' "
                             "3 numbers each")
        if not (np.all(np.isfinite(m)) and np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
            raise ValueError(f"{what} coefficients: values must be finite numbers")
        if abs(np.linalg.det(m)) < 0.5:
            raise ValueError(f"{what} coefficients: 'matrix' is not close to identity "
                             "(determinant below 0.5); is it the error matrix instead of I + E?")
        return cls(m, a, b)


@dataclass(frozen=True)
class CoefficientSet:
    """The compensation of one IMU: gyro and accelerometer triads, and the gyro
    g-sensitivity `g_sensitivity` (3, 3), rad/s per m/s^2 (zero: none) [15]."""

    gyro: TriadCoefficients = field(default_factory=TriadCoefficients)
    accel: TriadCoefficients = field(default_factory=TriadCoefficients)
    g_sensitivity: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))

    def __post_init__(self) -> None:
        g = np.asarray(self.g_sensitivity, dtype=float)
        if g.shape != (3, 3):
            raise ValueError("g_sensitivity must be a 3x3 matrix")
        object.__setattr__(self, "g_sensitivity", g)

    @classmethod
    def nominal(cls) -> CoefficientSet:
        return cls()

    @classmethod
    def from_errors(cls, errors: Mapping[str, float],
                    gyro_bias_radps: np.ndarray | None = None) -> CoefficientSet:
        """Coefficients whose compensation removes the given errors: the 24 SRT parameters
        and, when named, the g-sensitivities gxx ... gzz."""
        em = ErrorMatrices.from_dict(errors)
        return cls(
            gyro=TriadCoefficients(np.eye(3) + em.k_lin + em.k_mis, np.diag(em.k_asym).copy(),
                                   np.zeros(3) if gyro_bias_radps is None
                                   else np.asarray(gyro_bias_radps, dtype=float)),
            accel=TriadCoefficients(np.eye(3) + em.l_lin + em.l_mis, np.diag(em.l_asym).copy(),
                                    em.l_bias.copy()),
            g_sensitivity=em.g_sens.copy(),
        )

    @property
    def has_g_sensitivity(self) -> bool:
        return bool(np.any(self.g_sensitivity))

    def apply(self, dtheta: np.ndarray, dv: np.ndarray,
              dt: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Compensated (dtheta, dv), each (N, 3), from raw increments: the accelerometers
        first, then the gyros less G times the compensated velocity increment [15]."""
        dv_c = self.accel.compensate(dv, dt)
        if self.has_g_sensitivity:
            dtheta = dtheta - dv_c @ self.g_sensitivity.T
        return self.gyro.compensate(dtheta, dt), dv_c

    def distort(self, dtheta: np.ndarray, dv: np.ndarray,
                dt: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """The forward model, inverse of `apply`: raw (dtheta, dv) that an IMU with these
        errors outputs for true increments, each (N, 3)."""
        raw_theta = self.gyro.distort(dtheta, dt)
        if self.has_g_sensitivity:
            raw_theta = raw_theta + dv @ self.g_sensitivity.T
        return raw_theta, self.accel.distort(dv, dt)

    def updated(self, d_errors: np.ndarray, d_gyro_bias: np.ndarray) -> CoefficientSet:
        """The set after an SRT on data compensated with this set found `d_errors` (24,) or
        (33,) with the g-sensitivities, and a residual gyro bias `d_gyro_bias` (3,)
        (docs/srt-math.md section 8; G as in [16])."""
        em = ErrorMatrices.from_vector(d_errors)
        return CoefficientSet(
            gyro=self.gyro.updated(em.k_lin + em.k_mis, np.diag(em.k_asym),
                                   np.asarray(d_gyro_bias, dtype=float), symmetric=True),
            accel=self.accel.updated(em.l_lin + em.l_mis, np.diag(em.l_asym), em.l_bias,
                                     symmetric=False),
            g_sensitivity=self.g_sensitivity + self.gyro.matrix @ em.g_sens,
        )

    def error_vector(self, g_sensitivity: bool = False) -> np.ndarray:
        """The 24 SRT parameters this set compensates, shape (24,), PARAM_NAMES order; with
        g_sensitivity the 33 of ALL_NAMES (G row-major after them)."""
        mg, ma = self.gyro.matrix, self.accel.matrix
        p: dict[str, float] = {}
        for i, a in enumerate(_AX):
            p[f"k{a * 2}"] = mg[i, i] - 1.0
            p[f"k{a * 3}"] = self.gyro.asym[i]
            p[f"l{a * 2}"] = ma[i, i] - 1.0
            p[f"l{a * 3}"] = self.accel.asym[i]
            p[f"l{a}"] = self.accel.bias[i]
            for j, b in enumerate(_AX):
                if i != j:
                    p[f"m{a}{b}"] = ma[i, j]
                p[f"g{a}{b}"] = self.g_sensitivity[i, j]
        for a, b in ("xy", "yz", "zx"):
            i, j = _AX.index(a), _AX.index(b)
            p[f"n{a}{b}"] = mg[i, j] + mg[j, i]  # k_ij = k_ji = nu_ij / 2 [10]
        return np.array([p[n] for n in (ALL_NAMES if g_sensitivity else PARAM_NAMES)])

    def errors(self, g_sensitivity: bool = False) -> dict[str, float]:
        return dict_from_vector(self.error_vector(g_sensitivity))

    @property
    def gyro_bias(self) -> np.ndarray:
        return self.gyro.bias

    def as_dict(self) -> dict[str, Any]:
        """The JSON coefficient set; "g_sensitivity" (3x3, rad/s per m/s^2) only when the set
        has one, so that sets without it read as before."""
        d: dict[str, Any] = {"format": "srt-coefficients", "version": 1,
                             "gyro": self.gyro.as_dict(), "accel": self.accel.as_dict()}
        if self.has_g_sensitivity:
            d["g_sensitivity"] = self.g_sensitivity.tolist()
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> CoefficientSet:
        if not isinstance(d, Mapping) or "gyro" not in d or "accel" not in d:
            raise ValueError("coefficients must be an object with 'gyro' and 'accel' triads")
        g = np.zeros((3, 3))
        if "g_sensitivity" in d:
            try:
                g = np.array(d["g_sensitivity"], dtype=float)
            except (TypeError, ValueError):
                g = np.zeros(0)
            if g.shape != (3, 3) or not np.all(np.isfinite(g)):
                raise ValueError("coefficients: 'g_sensitivity' must be a 3x3 matrix of finite "
                                 "numbers (rad/s per m/s^2)")
        return cls(TriadCoefficients.from_dict(d["gyro"], "gyro"),
                   TriadCoefficients.from_dict(d["accel"], "accel"), g)
