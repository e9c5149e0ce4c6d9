"""The true attitude of the IMU on an imperfect two-axis fixture (docs/srt-math.md section 2).

Nominally C_B^F = Ry(outer) Rz(inner). The truth here is

    C_B^F(t) = R(a_o, outer') R(a_i, inner') C_mount

with a_o the outer axis in F (nominally y_F; `outer_tilt_rad` = its small components along
x_F (azimuth) and z_F (not horizontal)), a_i the inner axis in the outer-rotating frame
(nominally z; `inner_tilt_rad` = its components along x and y, y making it not
perpendicular to the outer axis), the true axis angles

    outer' = outer + outer_angle_scale * sin(outer) + outer_angle_offset_rad   (rad)

(likewise inner), and C_mount = Exp(mounting_rad x) the IMU mounting misalignment from B
to the inner-axis frame. The angle error is a once-per-turn encoder error whose slope at
zero is `*_angle_scale`: a scale error near the zero position that never accumulates over
full turns (a plain (1 + scale) * angle would make a fixture that has turned 360 deg off
by 2 pi scale for every later sequence, which no rotary encoder does).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from station.sim.physics.axis import Axis
from station.srt.earth import Site, c_f_ned
from station.srt.rotation import axis_angle, exp_so3


def _vec(x: Any, n: int) -> np.ndarray:
    return np.asarray(x, dtype=float).reshape(n)


@dataclass(frozen=True, eq=False)
class FixtureImperfections:
    """Small fixture errors; all zero means a perfect fixture. Radians / dimensionless."""

    inner_tilt_rad: np.ndarray = field(default_factory=lambda: np.zeros(2))  # (x, y)
    outer_tilt_rad: np.ndarray = field(default_factory=lambda: np.zeros(2))  # (x_F, z_F)
    inner_angle_scale: float = 0.0  # true = commanded + scale sin(commanded) + offset, rad
    inner_angle_offset_rad: float = 0.0
    outer_angle_scale: float = 0.0
    outer_angle_offset_rad: float = 0.0
    mounting_rad: np.ndarray = field(default_factory=lambda: np.zeros(3))  # C_mount = Exp(m x)

    def __post_init__(self) -> None:
        object.__setattr__(self, "inner_tilt_rad", _vec(self.inner_tilt_rad, 2))
        object.__setattr__(self, "outer_tilt_rad", _vec(self.outer_tilt_rad, 2))
        object.__setattr__(self, "mounting_rad", _vec(self.mounting_rad, 3))

    @classmethod
    def random(cls, size_rad: float, seed: int) -> FixtureImperfections:
        """Every component drawn from N(0, size_rad) (angle scales: N(0, size_rad) too)."""
        rng = np.random.default_rng([int(seed), 0xF1C])
        x = rng.normal(0.0, float(size_rad), 11)
        return cls(
            inner_tilt_rad=x[0:2],
            outer_tilt_rad=x[2:4],
            inner_angle_scale=float(x[4]),
            inner_angle_offset_rad=float(x[5]),
            outer_angle_scale=float(x[6]),
            outer_angle_offset_rad=float(x[7]),
            mounting_rad=x[8:11],
        )

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        return {k: (v.tolist() if isinstance(v, np.ndarray) else float(v)) for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FixtureImperfections:
        return cls(**d)


class FixtureTruth:
    """Inner and outer axis of one fixture, its imperfections and its heading at the site."""

    def __init__(
        self,
        imperfections: FixtureImperfections | None = None,
        heading_deg: float = 0.0,
        inner: Axis | None = None,
        outer: Axis | None = None,
    ) -> None:
        self.imperfections = imperfections or FixtureImperfections()
        self.heading_deg = float(heading_deg)
        self.inner = inner if inner is not None else Axis()
        self.outer = outer if outer is not None else Axis()
        im = self.imperfections
        a_o = np.array([im.outer_tilt_rad[0], 1.0, im.outer_tilt_rad[1]])
        a_i = np.array([im.inner_tilt_rad[0], im.inner_tilt_rad[1], 1.0])
        self._a_outer = a_o / np.linalg.norm(a_o)
        self._a_inner = a_i / np.linalg.norm(a_i)
        self._c_mount = exp_so3(im.mounting_rad)
        self._c_f_ned = c_f_ned(self.heading_deg)

    @classmethod
    def for_site(
        cls, site: Site, imperfections: FixtureImperfections | None = None
    ) -> FixtureTruth:
        return cls(imperfections, heading_deg=site.fixture_heading_deg)

    def snapshot(self) -> FixtureTruth:
        """The fixture with a copy of the axes' motion planned so far."""
        return FixtureTruth(self.imperfections, self.heading_deg, self.inner.snapshot(),
                            self.outer.snapshot())

    def true_angles_rad(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """True (inner, outer) axis angles, rad, shape of t, from the commanded angles."""
        im = self.imperfections
        inner_deg, _ = self.inner.evaluate(t)
        outer_deg, _ = self.outer.evaluate(t)
        inner = np.deg2rad(inner_deg)
        outer = np.deg2rad(outer_deg)
        inner = inner + im.inner_angle_scale * np.sin(inner) + im.inner_angle_offset_rad
        outer = outer + im.outer_angle_scale * np.sin(outer) + im.outer_angle_offset_rad
        return inner, outer

    def c_b_f(self, t: np.ndarray) -> np.ndarray:
        """True C_B^F(t), shape (N, 3, 3), for times t of shape (N,)."""
        inner, outer = self.true_angles_rad(np.asarray(t, dtype=float))
        c_outer = axis_angle(self._a_outer, outer)
        c_inner = axis_angle(self._a_inner, inner)
        return c_outer @ c_inner @ self._c_mount

    def c_b_ned(self, t: np.ndarray) -> np.ndarray:
        """True C_B^NED(t) = C_F^NED C_B^F(t), shape (N, 3, 3)."""
        return self._c_f_ned @ self.c_b_f(t)

    @property
    def c_f_ned(self) -> np.ndarray:
        """C_F^NED = Rz(heading), shape (3, 3)."""
        return self._c_f_ned
