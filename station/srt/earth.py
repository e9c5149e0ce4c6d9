"""Earth model of the test site: gravity and earth rate (docs/srt-math.md section 4)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from station.srt.rotation import rot_z

#: Earth rotation rate, rad/s (docs/srt-math.md section 4).
EARTH_RATE = 7.292115e-5


def normal_gravity(latitude_deg: float, height_m: float = 0.0) -> float:
    """WGS-84 normal gravity with the free-air correction, m/s^2 (docs/srt-math.md section 4)."""
    s2 = np.sin(np.deg2rad(latitude_deg)) ** 2
    g0 = 9.7803253359 * (1.0 + 0.00193185265241 * s2) / np.sqrt(1.0 - 0.00669437999013 * s2)
    return float(g0 - 3.086e-6 * height_m)


def earth_rate_ned(latitude_deg: float) -> np.ndarray:
    """w_IE^NED = w_e [cos(lat), 0, -sin(lat)], shape (3,), rad/s (eq. [2])."""
    lat = np.deg2rad(latitude_deg)
    return EARTH_RATE * np.array([np.cos(lat), 0.0, -np.sin(lat)])


def c_f_ned(fixture_heading_deg: float) -> np.ndarray:
    """C_F^NED = Rz(heading): fixture base frame to NED (docs/srt-math.md section 2)."""
    return rot_z(np.deg2rad(fixture_heading_deg))


@dataclass(frozen=True)
class Site:
    """The test site: where the fixture stands and how it is turned (docs/formats.md section 1).

    `gravity_mps2` is a surveyed plumb-bob gravity; without it `g` is WGS-84 normal gravity.
    """

    latitude_deg: float
    height_m: float = 0.0
    fixture_heading_deg: float = 0.0
    gravity_mps2: float | None = None

    @property
    def g(self) -> float:
        if self.gravity_mps2 is not None:
            return float(self.gravity_mps2)
        return normal_gravity(self.latitude_deg, self.height_m)

    def earth_rate_ned(self) -> np.ndarray:
        return earth_rate_ned(self.latitude_deg)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Site:
        """The site of a stored run, a recording's `site` or a config table (docs/formats.md):
        `latitude_deg` required, `height_m` and `fixture_heading_deg` default to 0,
        `gravity_mps2` optional. Raises ValueError naming a missing or non-numeric field."""
        if not isinstance(d, Mapping) or "latitude_deg" not in d:
            raise ValueError("the site has no latitude_deg")
        try:
            g = d.get("gravity_mps2")
            return cls(float(d["latitude_deg"]), float(d.get("height_m", 0.0)),
                       float(d.get("fixture_heading_deg", 0.0)),
                       None if g is None else float(g))
        except (TypeError, ValueError) as e:
            raise ValueError(f"the site has a field that is not a number: {e}") from None

    def as_dict(self) -> dict[str, float]:
        """The JSON form `from_dict` reads; `gravity_mps2` only when surveyed."""
        d = {"latitude_deg": float(self.latitude_deg), "height_m": float(self.height_m),
             "fixture_heading_deg": float(self.fixture_heading_deg)}
        if self.gravity_mps2 is not None:
            d["gravity_mps2"] = float(self.gravity_mps2)
        return d

    def c_f_ned(self) -> np.ndarray:
        return c_f_ned(self.fixture_heading_deg)
