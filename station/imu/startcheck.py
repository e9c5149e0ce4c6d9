"""The IMU settings checked against the data when a link opens.

A wrong device setting does not look like an error in the data: a STIM300 sending 500
samples/s read as 1000 shows one missing sample per datagram, datagrams terminated by
CR LF read without it cost a resync each, a wrong accelerometer range scales every
sample by 2. So the reader holds back the first packets of each connection and checks
them here before it publishes any (station.imu.reader); a mismatch is one configuration
error that names the setting, and no data reach the station.

- counter step: the greatest common divisor of the counter increments of the first
  packets must be the step the settings imply (STIM300: 2000 / sample_rate_hz, KVH: 1);
  drops only make some increments multiples of it.
- framing: the bytes must frame with the configured codec and termination; when they do
  not (no packets, or a resync per packet) the other termination and codec are tried,
  and the one that frames them is named.
- accelerometer output and range: a unit on the fixture feels 1 g at start. The mean
  specific force must be within 0.7 .. 1.4 g; otherwise the settings under which it
  would read 1 g are named. A unit being handled may read anything for a moment, so the
  reader judges GRAVITY_TRIES fresh batches before it calls this an error.

The gyro output type cannot be told from data at rest (earth rate and gyro bias are of
the same size in either unit); the runner catches it at the first rotation, when the
gyros see a different turn from the fixture's.
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np

from station.imu.codec import SampleBatch
from station.imu.framer import Framer
from station.imu.settings import ACCEL_UNITS, CODECS, OUTPUTS, ImuSettings
from station.imu.stim300 import ACCEL_LSB, INTERNAL_RATE_HZ, OUTPUT_RATES_HZ, TERMINATIONS

START_PACKETS = 64  # packets checked before the first block of a connection is published
MIN_DIFFS = 8  # counter increments needed to judge the step
PROBE_BYTES = 8192  # bytes framed with other settings when the configured ones fail
GRAVITY_BAND = (0.7, 1.4)  # g, at start
GRAVITY_TRIES = 3  # batches of START_PACKETS that must all miss 1 g before it is an error


def check_counter_step(settings: ImuSettings, counter: np.ndarray, modulus: int) -> str | None:
    d = np.diff(np.asarray(counter, dtype=np.int64)) % modulus
    d = d[d > 0]
    if len(d) < MIN_DIFFS:
        return None
    step = int(np.gcd.reduce(d))
    want = settings.counter_step
    if step == want:
        return None
    name = settings.codec
    if name == "stim300":
        rate = INTERNAL_RATE_HZ / step
        if INTERNAL_RATE_HZ % step == 0 and rate in OUTPUT_RATES_HZ:
            return (f"the STIM300's datagram counter steps by {step} per datagram: the unit "
                    f"outputs {rate:g} samples/s, but sample_rate_hz is "
                    f"{settings.sample_rate_hz:g} (a step of {want}); set sample_rate_hz = "
                    f"{rate:g} in [imu], or configure the unit for "
                    f"{settings.sample_rate_hz:g} samples/s")
    return (f"the {name} sequence counter steps by {step} per packet where the settings "
            f"expect {want} (codec {name}, sample_rate_hz {settings.sample_rate_hz:g}); "
            "check the unit's output rate and the codec setting")


def check_gravity(settings: ImuSettings, batch: SampleBatch) -> str | None:
    """The accelerometer output and range against 1 g at start."""
    g = _g_reading(settings, batch.accel)
    lo, hi = GRAVITY_BAND
    if lo <= g <= hi:
        return None
    fits = [alt for alt in _alternatives(settings)
            if abs(_g_reading(alt, _rescaled(settings, alt, batch.accel)) - 1.0) < 0.05]
    what = (f"the accelerometers read {g:.3g} g at start (a unit on the fixture feels 1 g) "
            f"with accel_output {settings.accel_output!r}"
            + (f", accel_range_g {settings.accel_range_g}" if settings.codec == "stim300"
               else f", accel_unit {settings.effective_accel_unit!r}")
            + f" and sample_rate_hz {settings.sample_rate_hz:g}")
    if fits:
        return what + "; the data read 1 g with " + " or ".join(
            _describe(settings, alt) for alt in fits) + ": set that in [imu]"
    return what + "; check the unit's accelerometer configuration and these settings"


def diagnose_framing(settings: ImuSettings, data: bytes) -> str | None:
    """When `data` frames better with another termination or codec, the setting to change."""
    mine, mine_resyncs = _frame(settings, data)
    if mine >= 8 and mine_resyncs <= 1:
        return None
    for alt in _framing_alternatives(settings):
        packets, resyncs = _frame(alt, data)
        if packets >= max(8, mine // 2) and resyncs <= 1:
            changes = _describe(settings, alt)
            return (f"the IMU data frame as {changes} ({packets} packets in the first "
                    f"{len(data)} bytes, {mine} with the settings"
                    + (f" and {mine_resyncs} resyncs" if mine_resyncs else "")
                    + "): set that in [imu]"
                    + (" or change the unit's line termination" if alt.codec == "stim300"
                       and alt.termination != settings.termination else ""))
    return None


# -- helpers ------------------------------------------------------------------------------


def _g_reading(settings: ImuSettings, accel: np.ndarray) -> float:
    _, dv = settings.to_increments(np.zeros_like(accel), accel)
    f = np.linalg.norm(dv.mean(axis=0)) * settings.sample_rate_hz
    return float(f / settings.gravity_mps2)


def _lsb(settings: ImuSettings) -> float:
    acc_g, inc_mps = ACCEL_LSB[settings.accel_range_g]
    return inc_mps if settings.accel_output == "increment" else acc_g


def _rescaled(settings: ImuSettings, alt: ImuSettings, accel: np.ndarray) -> np.ndarray:
    """The accelerometer fields as `alt` would decode the same raw data."""
    if settings.codec == "stim300":
        return accel / _lsb(settings) * _lsb(alt)
    return accel  # KVH fields are floats: only their interpretation changes


def _alternatives(settings: ImuSettings) -> list[ImuSettings]:
    out = []
    if settings.codec == "stim300":
        for output, rng in itertools.product(OUTPUTS, ACCEL_LSB):
            out.append(dataclasses.replace(settings, accel_output=output, accel_range_g=rng,
                                           accel_unit=None))
    else:
        for output, unit in itertools.product(OUTPUTS, ACCEL_UNITS):
            out.append(dataclasses.replace(settings, accel_output=output, accel_unit=unit))
    return [a for a in out if a != settings]


def _framing_alternatives(settings: ImuSettings) -> list[ImuSettings]:
    out = []
    for codec in CODECS:
        terms = TERMINATIONS if codec == "stim300" else ("none",)
        for term in terms:
            if codec == settings.codec and term == settings.termination:
                continue
            rate = settings.sample_rate_hz
            if codec == "stim300" and rate not in OUTPUT_RATES_HZ:
                rate = 1000.0
            out.append(dataclasses.replace(settings, codec=codec, termination=term,
                                           sample_rate_hz=rate, accel_unit=None))
    return out


def _frame(settings: ImuSettings, data: bytes) -> tuple[int, int]:
    framer = Framer(settings.make_codec())
    rows, _ = framer.feed(data)
    return len(rows), framer.counts.resyncs


def _describe(settings: ImuSettings, alt: ImuSettings) -> str:
    names = ("codec", "termination", "accel_output", "accel_range_g", "accel_unit")
    diff = [f"{n} = {getattr(alt, n)!r}" for n in names
            if getattr(alt, n) != getattr(settings, n) and getattr(alt, n) is not None]
    return ", ".join(diff) or "the same settings"
