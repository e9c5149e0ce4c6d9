"""The reader against STIM300 datagrams encoded here from the datasheet, not by our codec.

Sensonor TS1524 rev. 31, section 7.5.2: normal-mode datagram 0x93 (rate, acceleration,
inclination), 24-bit two's-complement big-endian fields, the datagram counter counting
the internal 2000 samples/s (so +2 per datagram at 1000 Hz, +4 at 500 Hz), a latency
field in microseconds, a CRC-32 (polynomial 0x04C11DB7, initial 0xFFFFFFFF, neither
reflected nor inverted) over the datagram followed by two zero dummy bytes, and an
optional CR LF line termination after the CRC.

The encoder and its bit-by-bit CRC below are written from that description alone. The
stream goes through a real pseudo-terminal into SerialImuReader: every datagram carries
its sample number in the gyro x field, so indices can be checked exactly.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import os
import time
import tty

import numpy as np
import pytest

from station.imu.reader import SerialImuReader
from station.imu.settings import ImuSettings
from station.imu.stream import ImuConfigError

pytestmark = pytest.mark.timeout(60)

G = 9.80665
GYRO_INC_LSB_DEG = 2.0**-21
ACC_INC_LSB_MPS = {10: 2.0**-22, 30: 2.0**-21}
ACC_G_LSB = {10: 2.0**-19}


def crc32_datasheet(data: bytes) -> int:
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte << 24
        for _ in range(8):
            crc = ((crc << 1) ^ 0x04C11DB7) if crc & 0x80000000 else crc << 1
            crc &= 0xFFFFFFFF
    return crc


def s24(value: int) -> bytes:
    assert -(2**23) <= value < 2**23
    return (value & 0xFFFFFF).to_bytes(3, "big")


def datagram(k: int, counter: int, *, latency_us: int = 506, crlf: bool = False,
             rate_hz: float = 1000.0, accel_mode: str = "increment", rng: int = 10,
             g: float = 1.0) -> bytes:
    """Datagram 0x93 of sample number k, at rest with z up (feeling `g` g)."""
    gyro = (k % 2**22, -7, 3)  # x: the sample number, as an LSB count
    if accel_mode == "increment":
        az = round(g * G / rate_hz / ACC_INC_LSB_MPS[rng])
    else:
        az = round(g / ACC_G_LSB[rng])
    body = bytes([0x93])
    body += b"".join(s24(v) for v in gyro) + b"\x00"
    body += s24(12) + s24(-30) + s24(az) + b"\x00"
    body += s24(0) + s24(0) + s24(2**22) + b"\x00"
    body += bytes([counter & 0xFF]) + latency_us.to_bytes(2, "big")
    assert len(body) == 34
    body += crc32_datasheet(body + b"\x00\x00").to_bytes(4, "big")
    return body + (b"\r\n" if crlf else b"")


def stream(n: int, rate_hz: float, *, crlf: bool = False, corrupt: frozenset[int] = frozenset(),
           drop: frozenset[int] = frozenset(), counter0: int = 7, **kw) -> bytes:
    step = 2000 // int(rate_hz)
    out = bytearray()
    for k in range(n):
        if k in drop:
            continue
        d = bytearray(datagram(k, counter0 + k * step, crlf=crlf, rate_hz=rate_hz, **kw))
        if k in corrupt:
            d[15] ^= 0x21  # an accelerometer byte: the CRC fails
        out += d
    return bytes(out)


class Pty:
    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)

    async def send(self, data: bytes, chunk: int = 2048) -> None:
        view = memoryview(data)
        while view:
            try:
                n = os.write(self.master, view[:chunk])
            except BlockingIOError:
                n = 0
            view = view[n:]
            await asyncio.sleep(0.002)

    def close(self) -> None:
        os.close(self.master)
        os.close(self.slave)


async def read(data: bytes, settings: ImuSettings) -> tuple[SerialImuReader, list]:
    pty = Pty()
    reader = SerialImuReader(dataclasses.replace(settings, port=pty.path))
    await reader.start()
    blocks: list = []
    sub = reader.blocks()

    async def consume() -> None:
        async for b in sub:
            blocks.append(b)

    task = asyncio.create_task(consume())
    try:
        deadline = time.monotonic() + 5
        while not reader.stats.connected or reader.stats.settling:
            assert time.monotonic() < deadline, "the reader did not open the pty"
            await asyncio.sleep(0.01)
        await pty.send(data)
        deadline = time.monotonic() + 5
        while reader.stats.bytes_received < len(data) and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.3)  # past the hold-back of the first packets
    finally:
        await reader.stop()
        pty.close()
    try:
        await asyncio.wait_for(task, 5)
    except ImuConfigError as e:
        blocks.append(e)
    return reader, blocks


def settings(rate: float, crlf: bool, **kw) -> ImuSettings:
    return ImuSettings(port="x", codec="stim300", sample_rate_hz=rate,
                       termination="crlf" if crlf else "none", **kw)


@pytest.mark.parametrize("rate", [1000.0, 500.0])
@pytest.mark.parametrize("crlf", [False, True], ids=["no-termination", "crlf"])
async def test_exact_samples_counts_and_indices(rate: float, crlf: bool) -> None:
    n = 3000
    corrupt = frozenset({100, 101, 102, 1500})
    drop = frozenset({700, 2000, 2001, 2002, 2003, 2004})
    reader, blocks = await read(stream(n, rate, crlf=crlf, corrupt=corrupt, drop=drop),
                                settings(rate, crlf))
    s = reader.stats
    assert s.config_error is None, s.config_error
    assert s.packets == n - len(corrupt) - len(drop)
    assert s.crc_errors == len(corrupt)
    assert s.missing == len(corrupt) + len(drop)  # nothing else: no 2x stretch
    assert s.last_index == n - 1
    assert s.resyncs == 2  # the two corruption bursts, none per datagram
    assert s.garbage_bytes == len(corrupt) * (40 if crlf else 38)
    assert s.latency_us == 506.0
    assert sum(b.missing_before for b in blocks) == s.missing
    # Exact indices: every sample's index is its sample number; time is (k + 1) / rate.
    for b in blocks:
        k = np.round(np.degrees(b.dtheta[:, 0]) / GYRO_INC_LSB_DEG).astype(int)
        np.testing.assert_array_equal(k, b.first_index + np.arange(b.n))
        np.testing.assert_allclose(b.t, (k + 1) / rate)
        np.testing.assert_allclose(b.dv[:, 2], G / rate, rtol=1e-5)
        assert len(b.raw) == b.n * (40 if crlf else 38)
    seen = np.concatenate([b.first_index + np.arange(b.n) for b in blocks])
    assert set(range(n)) - set(seen.tolist()) == corrupt | drop


@pytest.mark.parametrize(("data", "config", "words"), [
    (dict(rate_hz=500.0), dict(rate=1000.0), "steps by 4 per datagram: the unit outputs 500"),
    (dict(rate_hz=1000.0), dict(rate=500.0), "steps by 2 per datagram: the unit outputs 1000"),
    (dict(crlf=True), dict(crlf=False), "termination = 'crlf'"),
    (dict(crlf=False), dict(crlf=True), "termination = 'none'"),
    (dict(), dict(accel_range_g=30), "read 2 g at start"),
    (dict(accel_mode="rate"), dict(), "accel_output = 'rate'"),
], ids=["500-read-as-1000", "1000-read-as-500", "crlf-unset", "crlf-set", "range",
        "accel-output"])
async def test_settings_the_data_contradict_are_one_clear_error(data, config, words) -> None:
    data = {"rate_hz": 1000.0, "crlf": False, **data}
    config = {"rate": 1000.0, "crlf": False, **config}
    rate, crlf = config.pop("rate"), config.pop("crlf")
    reader, blocks = await read(stream(600, data.pop("rate_hz"), **data),
                                settings(rate, crlf, **config))
    s = reader.stats
    assert s.config_error is not None and words in s.config_error, s.config_error
    assert s.last_error == s.config_error
    # One error, and no data: not thousands of missing samples.
    assert s.packets == 0 and s.missing == 0
    assert len(blocks) == 1 and isinstance(blocks[0], ImuConfigError)
    if "range" in words:
        assert "accel_range_g = 10" in s.config_error


def test_encoder_agrees_with_the_station_codec() -> None:
    # The two encoders were written apart; one datagram each way.
    from station.imu.stim300 import Stim300Codec

    d = datagram(1234, 9)
    s = Stim300Codec("increment", "increment", 10).decode(d)
    assert s.counter == 9 and s.latency_us == 506.0
    assert math.isclose(math.degrees(s.gyro[0]), 1234 * GYRO_INC_LSB_DEG)
    assert s.gyro[1] < 0 and s.status == 0
    assert Stim300Codec("increment", "increment", 10, "crlf").decode(
        datagram(1, 2, crlf=True)).counter == 2


async def test_a_unit_handled_at_start_is_not_a_configuration_error() -> None:
    # 3 g for the first 100 ms (someone taps the unit), then at rest: the reader waits
    # for packets that read 1 g instead of blaming the settings.
    data = stream(100, 1000.0, g=3.0) + bytes(
        b for k in range(100, 1000) for b in datagram(k, 7 + 2 * k))
    reader, blocks = await read(data, settings(1000.0, False))
    s = reader.stats
    assert s.config_error is None and s.packets > 700
    k0 = round(np.degrees(blocks[0].dtheta[0, 0]) / GYRO_INC_LSB_DEG)
    assert 100 <= k0 < 300 and s.missing == 0
