"""One fixture axis: acceleration-limited motion as piecewise-constant acceleration.

The motion is a list of segments (start time, position, velocity, acceleration); within a
segment the angle is the exact quadratic p0 + v0 dt + a dt^2 / 2, so angle(t) and rate(t)
are known in closed form at any time (no integration). A command re-plans from the
current (position, velocity) at its time: segments after it are replaced.
Angles are the commanded (encoder) angles in degrees; imperfections live in FixtureTruth.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np

# A triangular profile whose peak rate differs from the start rate by less than this is
# treated as a pure deceleration (avoids zero-length segments from rounding).
_EPS_V = 1e-12


@dataclass(frozen=True)
class AxisState:
    """State of an axis at one time: commanded angle, rate and motion."""

    pos_deg: float
    vel_dps: float
    acc_dps2: float
    moving: bool
    target_deg: float | None  # None while running at a constant rate


def _positive(value: float, what: str) -> float:
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{what} must be a positive finite number, got {value!r}")
    return v


class Axis:
    """A fixture axis starting at rest at `initial_deg` at time `t0`."""

    def __init__(self, initial_deg: float = 0.0, t0: float = 0.0) -> None:
        # Parallel lists of segment start time, position, velocity, acceleration.
        self._t: list[float] = [float(t0)]
        self._p: list[float] = [float(initial_deg)]
        self._v: list[float] = [0.0]
        self._a: list[float] = [0.0]
        self._end = float(t0)  # time the planned motion ends (inf when running at rate)
        self._target: float | None = float(initial_deg)
        self._last_command = float(t0)
        self._arrays: tuple[np.ndarray, ...] | None = None
        # A command re-plans in several steps; evaluation in another thread (an IMU
        # simulator generating in an executor) must see the plan before or after, whole.
        self._lock = threading.RLock()

    # -- evaluation -----------------------------------------------------------------------
    def _segments(self) -> tuple[np.ndarray, ...]:
        with self._lock:
            if self._arrays is None:
                self._arrays = tuple(np.array(x) for x in (self._t, self._p, self._v, self._a))
            return self._arrays

    def snapshot(self) -> Axis:
        """A copy of the motion planned so far: later commands do not change it."""
        with self._lock:
            copy = Axis.__new__(Axis)
            copy._t, copy._p = list(self._t), list(self._p)
            copy._v, copy._a = list(self._v), list(self._a)
            copy._end, copy._target = self._end, self._target
            copy._last_command = self._last_command
            copy._arrays = self._arrays
            copy._lock = threading.RLock()
            return copy

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Commanded angle (deg) and rate (deg/s) at times t, arrays of the shape of t."""
        t = np.asarray(t, dtype=float)
        ts, ps, vs, as_ = self._segments()
        i = np.clip(np.searchsorted(ts, t, side="right") - 1, 0, len(ts) - 1)
        dt = t - ts[i]
        return ps[i] + vs[i] * dt + 0.5 * as_[i] * dt * dt, vs[i] + as_[i] * dt

    def state(self, t: float) -> AxisState:
        with self._lock:
            return self._state(t)

    def _state(self, t: float) -> AxisState:
        pos, vel = self.evaluate(np.array([float(t)]))
        i = max(0, int(np.searchsorted(self._segments()[0], t, side="right")) - 1)
        moving = t < self._end
        return AxisState(
            pos_deg=float(pos[0]),
            vel_dps=float(vel[0]) if moving else 0.0,
            acc_dps2=self._a[i] if moving else 0.0,
            moving=moving,
            target_deg=self._target,
        )

    def breakpoints(self) -> np.ndarray:
        """Start times of the motion segments (where the acceleration may jump), s."""
        return self._segments()[0]

    @property
    def motion_end(self) -> float:
        """Time the planned motion ends (math.inf while running at a constant rate)."""
        return self._end

    # -- planning -------------------------------------------------------------------------
    def _begin(self, t: float) -> tuple[float, float]:
        """Cut the plan at t and return the (position, velocity) to re-plan from."""
        t = float(t)
        if t < self._last_command:
            raise ValueError(
                f"axis command at t={t} is earlier than the previous command at "
                f"t={self._last_command}: commands must come in time order"
            )
        pos, vel = (float(x[0]) for x in self.evaluate(np.array([t])))
        if t >= self._end:
            vel = 0.0  # at rest (also removes rounding residue of the last deceleration)
        keep = int(np.searchsorted(np.array(self._t), t, side="left"))
        del self._t[keep:], self._p[keep:], self._v[keep:], self._a[keep:]
        self._last_command = t
        self._arrays = None
        return pos, vel

    def _push(self, t: float, p: float, v: float, a: float) -> None:
        self._t.append(t)
        self._p.append(p)
        self._v.append(v)
        self._a.append(a)

    def _plan_to(
        self, t: float, p: float, v: float, target: float, vmax: float, acc: float, dec: float
    ) -> float:
        """Append segments from (t, p, v) to rest at target; return the arrival time."""
        d = target - p
        if d == 0.0 and v == 0.0:
            self._push(t, target, 0.0, 0.0)
            return t
        s = math.copysign(1.0, d) if d != 0.0 else -math.copysign(1.0, v)
        vs = s * v  # speed towards the target (negative: moving away)
        stop_dist = vs * vs / (2.0 * dec) if vs > 0 else 0.0
        if vs < 0 or stop_dist > abs(d):
            # Moving away, or cannot stop in time: brake to rest, then plan from there.
            sv = math.copysign(1.0, v)
            tb = abs(v) / dec
            self._push(t, p, v, -sv * dec)
            p_stop = p + v * tb - 0.5 * sv * dec * tb * tb
            return self._plan_to(t + tb, p_stop, 0.0, target, vmax, acc, dec)
        dist = abs(d)
        if vs > vmax:
            # Faster than allowed: decelerate to vmax first.
            t1 = (vs - vmax) / dec
            d1 = (vs * vs - vmax * vmax) / (2.0 * dec)
            self._push(t, p, s * vs, -s * dec)
            t, p, vs = t + t1, p + s * d1, vmax
            dist -= d1
        d_up = (vmax * vmax - vs * vs) / (2.0 * acc)
        d_down = vmax * vmax / (2.0 * dec)
        if d_up + d_down <= dist:
            vp = vmax
            cruise = (dist - d_up - d_down) / vmax
        else:  # triangular: peak rate below vmax
            vp = math.sqrt(max((2.0 * acc * dec * dist + vs * vs * dec) / (acc + dec), vs * vs))
            cruise = 0.0
        t_up = (vp - vs) / acc
        if t_up > _EPS_V:
            self._push(t, p, s * vs, s * acc)
            p += s * (vs * t_up + 0.5 * acc * t_up * t_up)
            t += t_up
        if cruise > 0.0:
            self._push(t, p, s * vp, 0.0)
            p += s * vp * cruise
            t += cruise
        t_down = vp / dec
        self._push(t, p, s * vp, -s * dec)
        t += t_down
        self._push(t, target, 0.0, 0.0)  # arrive exactly at the target
        return t

    def move_absolute(
        self,
        t: float,
        target_deg: float,
        vel_dps: float,
        acc_dps2: float,
        dec_dps2: float | None = None,
    ) -> float:
        """Move to `target_deg` from time t; returns the planned arrival time."""
        target = float(target_deg)
        if not math.isfinite(target):
            raise ValueError(f"target angle must be finite, got {target_deg!r}")
        vmax = _positive(vel_dps, "velocity (deg/s)")
        acc = _positive(acc_dps2, "acceleration (deg/s^2)")
        dec = acc if dec_dps2 is None else _positive(dec_dps2, "deceleration (deg/s^2)")
        with self._lock:
            p, v = self._begin(t)
            self._end = self._plan_to(float(t), p, v, target, vmax, acc, dec)
            self._target = target
            self._arrays = None
            return self._end

    def move_relative(
        self,
        t: float,
        delta_deg: float,
        vel_dps: float,
        acc_dps2: float,
        dec_dps2: float | None = None,
    ) -> float:
        """Move by `delta_deg` from the angle at time t; returns the planned arrival time."""
        with self._lock:
            pos = float(self.evaluate(np.array([float(t)]))[0][0])
            return self.move_absolute(t, pos + float(delta_deg), vel_dps, acc_dps2, dec_dps2)

    def run_at_rate(self, t: float, rate_dps: float, acc_dps2: float) -> None:
        """Change rate to `rate_dps` (signed) with `acc_dps2` and keep turning."""
        rate = float(rate_dps)
        if not math.isfinite(rate):
            raise ValueError(f"rate must be finite, got {rate_dps!r}")
        acc = _positive(acc_dps2, "acceleration (deg/s^2)")
        with self._lock:
            self._run_at_rate(float(t), rate, acc)

    def _run_at_rate(self, t: float, rate: float, acc: float) -> None:
        p, v = self._begin(t)
        dv = rate - v
        if abs(dv) > 0.0:
            ta = abs(dv) / acc
            a = math.copysign(acc, dv)
            self._push(t, p, v, a)
            p += v * ta + 0.5 * a * ta * ta
            t += ta
        self._push(t, p, rate, 0.0)
        self._end = math.inf if rate != 0.0 else t
        self._target = None if rate != 0.0 else p
        self._arrays = None

    def stop(self, t: float, dec_dps2: float) -> float:
        """Decelerate to rest from time t; returns the time it stands still."""
        dec = _positive(dec_dps2, "deceleration (deg/s^2)")
        with self._lock:
            return self._stop(float(t), dec)

    def _stop(self, t: float, dec: float) -> float:
        p, v = self._begin(t)
        if v != 0.0:
            tb = abs(v) / dec
            a = -math.copysign(dec, v)
            self._push(t, p, v, a)
            p += v * tb + 0.5 * a * tb * tb
            t += tb
        self._push(t, p, 0.0, 0.0)
        self._end = t
        self._target = p
        self._arrays = None
        return t
