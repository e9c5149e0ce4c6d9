"""A ringing servo around a fixture axis model: the settle phase of a real drive.

After each motion ends (the profile reaches its target, or a stop brings the axis to
rest) the axis overshoots in its direction of travel and rings as a damped sinusoid:

    ring(t) = s A exp(-zeta w0 (t - te)) sin(wd (t - te)),   t > te

with s the sign of the final approach, w0 = 2 pi f and wd = w0 sqrt(1 - zeta^2). The rings
of successive motions add (a linear servo); a motion cut short by a new command never
rings. The ring is the axis really moving: the angle the IMU sees and the encoder angle
both include it, while MOVING (the motion profile) has already cleared. That is the case
a station judging a move by MOVING alone gets wrong (docs/fixture-register-map.md,
"Status bits").

`RingingAxis` wraps a station.sim.physics Axis and has the same methods, so it can stand
in the physics model's FixtureTruth (the IMU then sees the ring) and in the simulated
fixture controller (which reports it and waits for it to decay before IN_POSITION).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from station.sim.physics.axis import Axis, AxisState

# A ring is dropped once it has decayed below this fraction of its amplitude at every
# time still to be evaluated (commands come at or after the last generated sample, and
# the IMU simulator lags the commands by less than a minute of simulated time).
_NEGLIGIBLE = 1e-12
_LAG_S = 60.0


@dataclass(frozen=True)
class RingSpec:
    """amplitude_deg: first overshoot (before decay), deg. frequency_hz: natural frequency.
    damping_ratio: zeta, 0 < zeta < 1 (0.1: about ten visible swings)."""

    amplitude_deg: float
    frequency_hz: float
    damping_ratio: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.amplitude_deg) and self.amplitude_deg >= 0):
            raise ValueError(f"ring amplitude must be >= 0 deg, got {self.amplitude_deg!r}")
        if not (math.isfinite(self.frequency_hz) and self.frequency_hz > 0):
            raise ValueError(f"ring frequency must be > 0 Hz, got {self.frequency_hz!r}")
        if not 0 < self.damping_ratio < 1:
            raise ValueError(f"ring damping ratio must be in (0, 1), got {self.damping_ratio!r}")

    @property
    def decay_per_s(self) -> float:
        return self.damping_ratio * 2 * math.pi * self.frequency_hz

    @property
    def omega_d(self) -> float:
        return 2 * math.pi * self.frequency_hz * math.sqrt(1 - self.damping_ratio**2)


class RingingAxis:
    """`axis` with a ring after every motion end (see the module docstring)."""

    def __init__(self, axis: Axis, ring: RingSpec) -> None:
        self.axis = axis
        self.ring = ring
        # (start time, sign) of each ring; a tuple replaced whole, so the IMU simulator's
        # thread always evaluates one consistent set.
        self._rings: tuple[tuple[float, float], ...] = ()

    # -- commands (the AxisModel of station.sim.fixture_server) ------------------------

    def move_absolute(
        self, t: float, target_deg: float, vel_dps: float, acc_dps2: float,
        dec_dps2: float | None = None,
    ) -> float:  # fmt: skip
        end = self.axis.move_absolute(t, target_deg, vel_dps, acc_dps2, dec_dps2)
        self._replanned(t)
        return end

    def move_relative(
        self, t: float, delta_deg: float, vel_dps: float, acc_dps2: float,
        dec_dps2: float | None = None,
    ) -> float:  # fmt: skip
        end = self.axis.move_relative(t, delta_deg, vel_dps, acc_dps2, dec_dps2)
        self._replanned(t)
        return end

    def run_at_rate(self, t: float, rate_dps: float, acc_dps2: float) -> None:
        self.axis.run_at_rate(t, rate_dps, acc_dps2)
        self._replanned(t)

    def stop(self, t: float, dec_dps2: float) -> float:
        end = self.axis.stop(t, dec_dps2)
        self._replanned(t)
        return end

    def _replanned(self, t: float) -> None:
        horizon = _LAG_S + math.log(1 / _NEGLIGIBLE) / self.ring.decay_per_s
        # Rings of earlier plans that had not started by t never happen (the motion was
        # cut); rings long decayed are dropped.
        rings = [(te, s) for te, s in self._rings if te <= t and te + horizon > t]
        te = self.axis.motion_end
        if math.isfinite(te) and te > t:
            _, v = self.axis.evaluate(np.array([max(t, te - 1e-6)]))
            if v[0] != 0.0:
                rings.append((te, math.copysign(1.0, float(v[0]))))
        self._rings = tuple(rings)

    # -- evaluation (what physics.FixtureTruth and the controller read) ----------------

    def _ring(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r = self.ring
        pos = np.zeros_like(t)
        vel = np.zeros_like(t)
        sigma, wd = r.decay_per_s, r.omega_d
        for te, s in self._rings:
            dt = t - te
            on = dt > 0
            if not on.any():
                continue
            d = np.where(on, dt, 0.0)
            env = s * r.amplitude_deg * np.exp(-sigma * d)
            pos += np.where(on, env * np.sin(wd * d), 0.0)
            vel += np.where(on, env * (wd * np.cos(wd * d) - sigma * np.sin(wd * d)), 0.0)
        return pos, vel

    def snapshot(self) -> RingingAxis:
        """A copy of the motion and rings so far: later commands do not change it."""
        copy = RingingAxis(self.axis.snapshot(), self.ring)
        copy._rings = self._rings
        return copy

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.asarray(t, dtype=float)
        pos, vel = self.axis.evaluate(t)
        ring_pos, ring_vel = self._ring(t)
        return pos + ring_pos, vel + ring_vel

    def state(self, t: float) -> AxisState:
        st = self.axis.state(t)
        ring_pos, ring_vel = self._ring(np.array([float(t)]))
        return AxisState(
            pos_deg=st.pos_deg + float(ring_pos[0]), vel_dps=st.vel_dps + float(ring_vel[0]),
            acc_dps2=st.acc_dps2, moving=st.moving, target_deg=st.target_deg,
        )  # fmt: skip

    def envelope(self, t: float) -> float:
        """Bound of |ring| at time t, deg (what a drive's in-position window waits out)."""
        sigma = self.ring.decay_per_s
        return sum(
            self.ring.amplitude_deg * math.exp(-sigma * (t - te))
            for te, _ in self._rings if te <= t
        )  # fmt: skip

    def breakpoints(self) -> np.ndarray:
        # A ring starts at a motion end, which is already a breakpoint of the profile.
        return self.axis.breakpoints()

    @property
    def motion_end(self) -> float:
        return self.axis.motion_end
