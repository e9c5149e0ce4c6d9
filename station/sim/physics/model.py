"""One simulated unit on one fixture at one site, generating IMU samples online.

The fixture simulator commands `model.fixture.inner` / `.outer` at `model.command_time()`
while the IMU simulator calls `model.generate(n)`; samples already generated never change
because a command never takes effect before `model.time`.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from station.sim.physics.fixture_model import FixtureTruth
from station.sim.physics.imu_model import (
    ImuErrors,
    NoiseModel,
    NoiseStream,
    Quantization,
    Quantizer,
    apply_errors,
)
from station.sim.physics.kinematics import c_b_i, true_increments
from station.srt.earth import Site


class Clock(Protocol):
    def now(self) -> float: ...


@dataclass(frozen=True)
class Reserved:
    """Sample times (n + 1 edges) and the fixture motion they are computed with."""

    times: np.ndarray
    fixture: FixtureTruth


class PhysicsModel:
    """Truth kinematics + sensor model; stateful, continues exactly across `generate` calls.

    Sample k (k = 1, 2, ...) is the increment over (t0 + (k-1)/rate, t0 + k/rate].
    """

    def __init__(
        self,
        site: Site,
        unit: ImuErrors,
        noise: NoiseModel | None,
        fixture: FixtureTruth,
        sample_rate_hz: float,
        seed: int,
        t0: float = 0.0,
        quantization: Quantization | None = None,
    ) -> None:
        rate = float(sample_rate_hz)
        if not (np.isfinite(rate) and rate > 0):
            raise ValueError(f"sample rate must be positive, got {sample_rate_hz!r}")
        if int(seed) < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed}")
        if abs(fixture.heading_deg - site.fixture_heading_deg) > 1e-12:
            raise ValueError(
                f"fixture heading {fixture.heading_deg} deg differs from the site's "
                f"{site.fixture_heading_deg} deg: build it with FixtureTruth.for_site(site, ...)"
            )
        self.site = site
        self.unit = unit
        self.noise = noise
        self.fixture = fixture
        self.sample_rate_hz = rate
        self.seed = int(seed)
        self.t0 = float(t0)
        self.count = 0  # samples generated so far
        #: Optional pacing clock (SimClock); command_time() never precedes its now().
        self.clock: Clock | None = None
        # generate() may run in an executor thread while commands arrive on the event loop:
        # the lock guards the count and the time up to which samples are being computed.
        self._lock = threading.Lock()
        self._reserved_until = self.t0
        self._matrices = unit.matrices()
        self._noise = NoiseStream(noise, rate, seed) if noise is not None else None
        self.quantization = quantization
        q = quantization or Quantization()
        self._quant = (Quantizer(q.gyro_rad), Quantizer(q.accel_mps))

    @property
    def dt(self) -> float:
        return 1.0 / self.sample_rate_hz

    @property
    def time(self) -> float:
        """End time of the last generated sample, s."""
        return self.time_of(self.count)

    def time_of(self, k: int) -> float:
        """End time of sample k (k = 0 is the start time t0), s."""
        return self.t0 + k / self.sample_rate_hz

    def command_time(self) -> float:
        """When a command received now takes effect: never before the end of the samples
        generated (or being generated), nor before the pacing clock's now()."""
        with self._lock:
            t = max(self.time, self._reserved_until)
        if self.clock is not None:
            t = max(t, float(self.clock.now()))
        return t

    def samples_until(self, t: float) -> int:
        """Number of further samples needed for `time` to reach at least t."""
        k = int(np.ceil((float(t) - self.t0) * self.sample_rate_hz - 1e-9))
        return max(0, k - self.count)

    def generate(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Next n samples: t (n,) s, dtheta (n, 3) rad, dv (n, 3) m/s, as the IMU outputs them."""
        return self.compute(self.reserve(n))

    def reserve(self, n: int) -> Reserved:
        """The times of the next n samples, with a copy of the fixture's motion so far:
        `compute` needs no lock against commands, which take effect after these times
        (`command_time`). Reservations of one model are computed in order."""
        n = int(n)
        if n < 0:
            raise ValueError(f"cannot generate a negative number of samples ({n})")
        with self._lock:
            k = self.count + np.arange(n + 1)
            times = self.t0 + k / self.sample_rate_hz
            self._reserved_until = float(times[-1])
        return Reserved(times, self.fixture.snapshot())

    def compute(self, r: Reserved) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The samples of a reservation: t, dtheta, dv (see `generate`)."""
        times = r.times
        n = len(times) - 1
        dtheta_true, dv_true = true_increments(self.site, r.fixture, times)
        gyro_bias: np.ndarray = self.unit.gyro_bias_radps
        accel_bias: np.ndarray | None = None
        if self._noise is not None:
            noise = self._noise.draw(n)
            gyro_bias = gyro_bias + noise.gyro_bias_radps
            accel_bias = noise.accel_bias_mps2
        if self.unit.thermal is not None:
            # The bias ramp at each increment's middle, time counted from t0.
            g_t, a_t = self.unit.thermal.biases(0.5 * (times[:-1] + times[1:]) - self.t0)
            gyro_bias = gyro_bias + g_t
            accel_bias = a_t if accel_bias is None else accel_bias + a_t
        dtheta, dv = apply_errors(self._matrices, gyro_bias, dtheta_true, dv_true, self.dt,
                                  accel_bias)
        if self._noise is not None:
            dtheta += noise.gyro_rad
            dv += noise.accel_mps
        dtheta, dv = self._quant[0](dtheta), self._quant[1](dv)
        with self._lock:
            self.count += n
        return times[1:], dtheta, dv

    def temperature_c(self, t: np.ndarray) -> np.ndarray:
        """The unit's temperature at times t, degC (25 without a thermal model)."""
        t = np.asarray(t, dtype=float)
        if self.unit.thermal is None:
            return np.full(t.shape, 25.0)
        return self.unit.thermal.temperature_c(t - self.t0)

    def c_b_i(self, t: np.ndarray) -> np.ndarray:
        """True attitude C_B^I(t), shape (N, 3, 3) (I = E at t = 0)."""
        return c_b_i(self.site, self.fixture, t)
