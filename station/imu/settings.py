"""IMU device settings (the `[imu]` table of the station configuration) and the
conversion of decoded samples to SI increments."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from station.imu.codec import Codec
from station.imu.kvh1750 import Kvh1750Codec
from station.imu.stim300 import ACCEL_LSB, OUTPUT_RATES_HZ, TERMINATIONS, Stim300Codec
from station.imu.stim300 import counter_step as stim300_counter_step

CODECS = ("kvh1750", "stim300")
OUTPUTS = ("increment", "rate")
ACCEL_UNITS = ("g", "mps2")
STANDARD_GRAVITY = 9.80665


@dataclass(frozen=True)
class ImuSettings:
    """How the station talks to the IMU and reads its fields.

    port: device path (/dev/ttyUSB0, a pty) or pyserial URL (socket://127.0.0.1:PORT).
    baud: line rate. codec: message format. sample_rate_hz: the IMU's output rate (sets
    the sample clock). gyro_output / accel_output: whether the device is set to send
    increments (angle, velocity) or rates (angular rate, acceleration). accel_unit: the
    unit of the accelerometer fields, "g" (g or g*s) or "mps2" (m/s^2 or m/s); None takes
    the codec's own unit (KVH: g; STIM300: g for acceleration, m/s for increments).
    gravity_mps2: the g the device uses to scale its accelerometer output in g units
    (the KVH uses standard gravity). accel_range_g: STIM300 accelerometer range.
    termination: STIM300 line termination, "none" or "crlf" (CR LF after each datagram).
    The STIM300's sample_rate_hz must be one of its output rates: its datagram counter
    steps by 2000 / sample_rate_hz (`counter_step`). These device settings are checked
    against the data when the link opens (station.imu.startcheck).
    stale_window_s: at open, input keeps being discarded as buffered before the open
    (reader-side settle) until the line has been quiet for a moment or for at most this
    long; 0 keeps everything after the port's own flush.
    """

    port: str
    baud: int = 921600
    codec: str = "kvh1750"
    sample_rate_hz: float = 1000.0
    gyro_output: str = "increment"
    accel_output: str = "increment"
    accel_unit: str | None = None
    gravity_mps2: float = STANDARD_GRAVITY
    accel_range_g: int = 10
    termination: str = "none"
    stale_window_s: float = 0.1

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> ValueError:
            return ValueError(f"IMU setting '{name}' {why}")

        if not isinstance(self.port, str) or not self.port:
            raise bad("port", "must be a device path or a URL such as socket://127.0.0.1:PORT")
        if not isinstance(self.baud, int) or isinstance(self.baud, bool) or self.baud <= 0:
            raise bad("baud", f"must be a positive integer, got {self.baud!r}")
        if self.codec not in CODECS:
            raise bad("codec", f"must be one of {', '.join(CODECS)}, got {self.codec!r}")
        if not _positive_number(self.sample_rate_hz):
            raise bad("sample_rate_hz", f"must be a positive number, got {self.sample_rate_hz!r}")
        for name in ("gyro_output", "accel_output"):
            if getattr(self, name) not in OUTPUTS:
                raise bad(name, f"must be 'increment' or 'rate', got {getattr(self, name)!r}")
        if self.accel_unit is not None and self.accel_unit not in ACCEL_UNITS:
            raise bad("accel_unit", f"must be 'g' or 'mps2', got {self.accel_unit!r}")
        if not _positive_number(self.gravity_mps2) or not 9.7 < self.gravity_mps2 < 9.9:
            raise bad("gravity_mps2", f"must be about 9.8 m/s^2, got {self.gravity_mps2!r}")
        if not _number(self.stale_window_s) or not 0 <= self.stale_window_s <= 10:
            raise bad("stale_window_s", f"must be 0..10 s, got {self.stale_window_s!r}")
        if self.termination not in TERMINATIONS:
            raise bad("termination", f"must be 'none' or 'crlf', got {self.termination!r}")
        if self.codec != "stim300" and self.termination != "none":
            raise bad("termination", f"is a stim300 setting; the {self.codec} has none")
        if self.codec == "stim300":
            if self.sample_rate_hz not in OUTPUT_RATES_HZ:
                raise bad("sample_rate_hz", f"must be a STIM300 output rate "
                          f"({', '.join(map(str, OUTPUT_RATES_HZ))}), got {self.sample_rate_hz!r}")
            if self.accel_range_g not in ACCEL_LSB:
                raise bad("accel_range_g", f"must be one of {sorted(ACCEL_LSB)} for the "
                          f"stim300, got {self.accel_range_g!r}")
            native = "mps2" if self.accel_output == "increment" else "g"
            if self.accel_unit not in (None, native):
                raise bad("accel_unit", f"must be {native!r} for a stim300 with accel_output "
                          f"{self.accel_output!r} (the STIM300 sends acceleration in g and "
                          "velocity increments in m/s)")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ImuSettings:
        """Settings from a config table; unknown or missing keys are errors that name them."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(
                f"unknown IMU setting(s) {', '.join(map(repr, unknown))}; "
                f"known settings are {', '.join(sorted(known))}"
            )
        if "port" not in d:
            raise ValueError("IMU setting 'port' is missing, and has no default")
        values = dict(d)
        for name in ("sample_rate_hz", "stale_window_s"):
            if isinstance(values.get(name), int) and not isinstance(values.get(name), bool):
                values[name] = float(values[name])
        return cls(**values)

    #: The settings that decide how packets decode (not how the link is opened).
    DECODING = ("codec", "sample_rate_hz", "gyro_output", "accel_output", "accel_unit",
                "gravity_mps2", "accel_range_g", "termination")

    def decoding(self) -> dict[str, Any]:
        """The settings packets need to be decoded again, stored with raw data."""
        return {name: getattr(self, name) for name in self.DECODING}

    @classmethod
    def from_decoding(cls, d: dict[str, Any]) -> ImuSettings:
        """Settings that decode stored packets (no link: the port is a placeholder)."""
        return cls.from_dict({**{k: d[k] for k in cls.DECODING}, "port": "stored-packets"})

    @property
    def sample_interval_s(self) -> float:
        return 1.0 / self.sample_rate_hz

    @property
    def counter_step(self) -> int:
        """The device's sequence counter increment per sample (STIM300: 2000 / rate)."""
        if self.codec == "stim300":
            return stim300_counter_step(self.sample_rate_hz)
        return 1

    @property
    def effective_accel_unit(self) -> str:
        if self.accel_unit is not None:
            return self.accel_unit
        if self.codec == "stim300":
            return "mps2" if self.accel_output == "increment" else "g"
        return "g"

    def make_codec(self) -> Codec:
        if self.codec == "kvh1750":
            return Kvh1750Codec()
        return Stim300Codec(self.gyro_output, self.accel_output, self.accel_range_g,
                            self.termination)

    def to_increments(self, gyro: np.ndarray, accel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """SI increments from decoded fields.

        gyro : (n, 3) rad or rad/s; accel : (n, 3) in `effective_accel_unit` (per sample or
        per second). Returns dtheta (n, 3) rad and dv (n, 3) m/s; rates are multiplied by
        the sample interval.
        """
        dt = self.sample_interval_s
        dtheta = np.asarray(gyro, dtype=np.float64)
        if self.gyro_output == "rate":
            dtheta = dtheta * dt
        dv = np.asarray(accel, dtype=np.float64)
        if self.effective_accel_unit == "g":
            dv = dv * self.gravity_mps2
        if self.accel_output == "rate":
            dv = dv * dt
        return dtheta, dv

    def from_increments(
        self, dtheta: np.ndarray, dv: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The inverse of `to_increments`: the fields a device with these settings sends."""
        dt = self.sample_interval_s
        gyro = np.asarray(dtheta, dtype=np.float64)
        if self.gyro_output == "rate":
            gyro = gyro / dt
        accel = np.asarray(dv, dtype=np.float64)
        if self.effective_accel_unit == "g":
            accel = accel / self.gravity_mps2
        if self.accel_output == "rate":
            accel = accel / dt
        return gyro, accel


def _number(x: object) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and bool(np.isfinite(x))


def _positive_number(x: object) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and np.isfinite(x) and x > 0
