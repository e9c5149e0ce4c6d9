"""Data checks on IMU samples: is the unit still, is a window clean. Pure functions.

Stillness is judged on means over a few parts of the data, not on single samples, so
that sensor noise of a MEMS unit at 1 kHz does not count as motion: the mean angular
rate of each part must stay below `max_rate_dps`, and the mean specific force of the
parts must not differ by more than `max_accel_std_mps2` (as a standard deviation).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PARTS = 5


@dataclass(frozen=True)
class Stillness:
    still: bool
    max_rate_dps: float  # largest mean angular rate of a part
    accel_spread_mps2: float  # std of the parts' mean specific force (worst axis)
    samples: int

    def describe(self) -> str:
        return (f"rate {self.max_rate_dps:.4f} deg/s, specific-force spread "
                f"{self.accel_spread_mps2:.4f} m/s^2 over {self.samples} samples")

    def as_dict(self) -> dict[str, float | int | bool]:
        return {"still": self.still, "max_rate_dps": self.max_rate_dps,
                "accel_spread_mps2": self.accel_spread_mps2, "samples": self.samples}


def stillness(t: np.ndarray, dtheta: np.ndarray, dv: np.ndarray, *, max_rate_dps: float,
              max_accel_std_mps2: float) -> Stillness:
    """Judge samples t (N,) s, dtheta (N, 3) rad, dv (N, 3) m/s for stillness."""
    n = len(t)
    if n < 2 * PARTS:
        return Stillness(False, float("inf"), float("inf"), n)
    dt = np.diff(t)
    step = float(np.median(dt))
    rates, forces = [], []
    for idx in np.array_split(np.arange(n), PARTS):
        span = len(idx) * step
        rates.append(np.linalg.norm(dtheta[idx].sum(axis=0)) / span)
        forces.append(dv[idx].sum(axis=0) / span)
    max_rate = float(np.degrees(max(rates)))
    spread = float(np.max(np.std(np.array(forces), axis=0)))
    still = bool(max_rate < max_rate_dps and spread < max_accel_std_mps2)
    return Stillness(still, max_rate, spread, n)
