"""Sensonor STIM300 normal-mode datagram 0x93: rate, acceleration, inclination (38 bytes).

After the datasheet (Sensonor TS1524 rev. 31, section 7.5.2 "normal mode datagrams"; the
open rock-drivers and vortexntnu STIM300 drivers agree). Layout (big-endian; each sensor
field is 24-bit two's complement):

| offset | bytes | field |
|---|---|---|
| 0 | 1 | identifier 0x93 (rate, acceleration, inclination) |
| 1, 4, 7 | 3 each | gyro x, y, z |
| 10 | 1 | gyro status |
| 11, 14, 17 | 3 each | accelerometer x, y, z |
| 20 | 1 | accelerometer status |
| 21, 24, 27 | 3 each | inclinometer x, y, z |
| 30 | 1 | inclinometer status |
| 31 | 1 | datagram counter 0-255 |
| 32 | 2 | latency, microseconds (u16) |
| 34 | 4 | CRC-32/MPEG-2 of bytes 0-33 followed by 2 zero "dummy" bytes |
| 38 | 2 | CR LF, only with the line termination setting on (not in the CRC) |

Datagram counter (datasheet 7.5.2.2.18): it counts the sensor's internal samples, 2000
per second, so it steps by 2000 / output rate per datagram (1 at 2000 Hz, 2 at 1000 Hz,
4 at 500 Hz, 8 at 250 Hz, 16 at 125 Hz) and wraps at 256. `counter_step` gives the step
for an output rate; the reader checks the data against it at start.

Latency: microseconds from the moment the sample was taken to the start of the
datagram's transmission (for time-stamping; the station's sample clock does not need it,
the reader reports it).

Scale factors (datasheet; the output type and the accelerometer range are device
settings, chosen when the unit is configured, so they are settings here too):

- gyro: angular rate 2^-14 deg/s per LSB; angle increment 2^-21 deg per LSB.
- accelerometer, by range: 5 g: 2^-20 g or 2^-23 m/s; 10 g: 2^-19 g or 2^-22 m/s;
  30 g: 2^-18 g or 2^-21 m/s; 80 g: 2^-16 g or 2^-19 m/s (acceleration or velocity
  increment).
- inclinometer: 2^-22 g or 2^-25 m/s (not used by the station; the simulator sends 0).

So the accelerometer unit follows the output type: acceleration in g, velocity
increments in m/s (`native_accel_unit`). Gyro values are converted to rad or rad/s.
The status word is gyro status | accel status << 8 | incl status << 16; 0 is healthy.
The datagram carries no temperature (0x97 and later do): `temperature` is NaN.
"""

from __future__ import annotations

import math

import numpy as np

from station.imu.codec import CrcPacketCodec, SampleBatch

IDENTIFIER = 0x93
HEADER = bytes([IDENTIFIER])
INTERNAL_RATE_HZ = 2000  # the counter counts these samples
OUTPUT_RATES_HZ = (125, 250, 500, 1000, 2000)
TERMINATIONS = {"none": b"", "crlf": b"\r\n"}
GYRO_LSB_DEG = {"rate": 2.0**-14, "increment": 2.0**-21}
ACCEL_LSB = {  # range g -> (acceleration g/LSB, velocity increment (m/s)/LSB)
    5: (2.0**-20, 2.0**-23),
    10: (2.0**-19, 2.0**-22),
    30: (2.0**-18, 2.0**-21),
    80: (2.0**-16, 2.0**-19),
}
_GYRO_COLS = (1, 4, 7)
_ACCEL_COLS = (11, 14, 17)


def counter_step(rate_hz: float) -> int:
    """Datagram counter increment per datagram at output rate `rate_hz` (datasheet
    7.5.2.2.18); ValueError for a rate the STIM300 does not offer."""
    if rate_hz not in OUTPUT_RATES_HZ:
        raise ValueError(
            f"a STIM300 outputs {', '.join(map(str, OUTPUT_RATES_HZ))} samples/s, "
            f"not {rate_hz:g}"
        )
    return int(INTERNAL_RATE_HZ // rate_hz)


def _int24(packets: np.ndarray, starts: tuple[int, ...]) -> np.ndarray:
    """(n, len(starts)) int64 from big-endian 24-bit two's-complement fields."""
    cols = [
        (packets[:, s].astype(np.int64) << 16)
        | (packets[:, s + 1].astype(np.int64) << 8)
        | packets[:, s + 2].astype(np.int64)
        for s in starts
    ]
    v = np.stack(cols, axis=1)
    return v - ((v & 0x800000) << 1)


def _put_int24(out: np.ndarray, starts: tuple[int, ...], values: np.ndarray) -> None:
    v = values.astype(np.int64) & 0xFFFFFF
    for k, s in enumerate(starts):
        out[:, s] = (v[:, k] >> 16) & 0xFF
        out[:, s + 1] = (v[:, k] >> 8) & 0xFF
        out[:, s + 2] = v[:, k] & 0xFF


class Stim300Codec(CrcPacketCodec):
    """STIM300 datagram 0x93 with the given output types and accelerometer range."""

    name = "stim300"
    packet_size = 38
    header = HEADER
    crc_span = 34
    crc_length = 36
    counter_modulus = 256
    all_ok_status = 0

    def __init__(
        self, gyro_output: str = "increment", accel_output: str = "increment",
        accel_range_g: int = 10, termination: str = "none",
    ) -> None:
        if gyro_output not in GYRO_LSB_DEG:
            raise ValueError(
                f"stim300 gyro_output must be 'increment' or 'rate', got {gyro_output!r}"
            )
        if accel_output not in ("increment", "rate"):
            raise ValueError(
                f"stim300 accel_output must be 'increment' or 'rate', got {accel_output!r}"
            )
        if accel_range_g not in ACCEL_LSB:
            raise ValueError(
                f"stim300 accel_range_g must be one of {sorted(ACCEL_LSB)}, got {accel_range_g!r}"
            )
        if termination not in TERMINATIONS:
            raise ValueError(
                f"stim300 termination must be 'none' or 'crlf', got {termination!r}"
            )
        self.termination = termination
        self.trailer = TERMINATIONS[termination]
        self.packet_size = 38 + len(self.trailer)
        self.gyro_lsb = math.radians(GYRO_LSB_DEG[gyro_output])  # rad or rad/s per LSB
        acc_g, inc_mps = ACCEL_LSB[accel_range_g]
        self.accel_lsb = inc_mps if accel_output == "increment" else acc_g
        self.native_accel_unit = "mps2" if accel_output == "increment" else "g"
        super().__init__()

    def encode_batch(self, batch: SampleBatch) -> bytes:
        n = len(batch)
        out = np.zeros((n, self.packet_size), dtype=np.uint8)
        out[:, 0] = IDENTIFIER
        lim = 2**23 - 1
        gyro = np.clip(np.round(np.asarray(batch.gyro) / self.gyro_lsb), -lim - 1, lim)
        accel = np.clip(np.round(np.asarray(batch.accel) / self.accel_lsb), -lim - 1, lim)
        _put_int24(out, _GYRO_COLS, gyro)
        _put_int24(out, _ACCEL_COLS, accel)
        status = np.asarray(batch.status, dtype=np.int64)
        out[:, 10] = status & 0xFF
        out[:, 20] = (status >> 8) & 0xFF
        out[:, 30] = (status >> 16) & 0xFF
        out[:, 31] = np.asarray(batch.counter, dtype=np.int64) % 256
        if batch.latency_us is not None:
            latency = np.clip(np.round(np.asarray(batch.latency_us)), 0, 0xFFFF).astype(">u2")
            out[:, 32:34] = latency.view(np.uint8).reshape(n, 2)
        crc = self._crc.of_rows(out[:, :34])
        out[:, 34:38] = crc.astype(">u4").view(np.uint8).reshape(n, 4)
        if self.trailer:
            out[:, 38:] = np.frombuffer(self.trailer, dtype=np.uint8)
        return out.tobytes()

    def decode_batch(self, packets: np.ndarray) -> SampleBatch:
        status = (
            packets[:, 10].astype(np.int64)
            | (packets[:, 20].astype(np.int64) << 8)
            | (packets[:, 30].astype(np.int64) << 16)
        )
        return SampleBatch(
            counter=packets[:, 31].astype(np.int64),
            status=status,
            gyro=_int24(packets, _GYRO_COLS) * self.gyro_lsb,
            accel=_int24(packets, _ACCEL_COLS) * self.accel_lsb,
            temperature=np.full(len(packets), np.nan),
            latency_us=(packets[:, 32].astype(np.int64) << 8 | packets[:, 33]).astype(float),
        )

    def status_ok(self, status: np.ndarray) -> np.ndarray:
        # Gyro and accelerometer status must be clean; the inclinometers are not used.
        return (np.asarray(status) & 0xFFFF) == 0
