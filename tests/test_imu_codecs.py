"""Codecs, CRC, settings and framing, on bytes (no link)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from station.imu.codec import ImuSample, SampleBatch
from station.imu.crc import FixedLengthCrc, crc32_mpeg2
from station.imu.framer import Framer
from station.imu.kvh1750 import Kvh1750Codec
from station.imu.settings import ImuSettings
from station.imu.stim300 import Stim300Codec

VECTOR = bytes.fromhex(
    "fe81ff55 37a96a6e 38586c1f b75bf862 bf803e78 bb650d28 3b0a37ac 77 3d 0028 4bfa34d8"
)


def test_crc_known_answer() -> None:
    assert crc32_mpeg2(b"123456789") == 0x0376E6E7
    rows = np.frombuffer(b"123456789", dtype=np.uint8).reshape(1, 9)
    assert int(FixedLengthCrc(9).of_rows(rows)[0]) == 0x0376E6E7


def test_batch_crc_equals_bytewise_crc_with_zero_padding() -> None:
    rng = np.random.default_rng(1)
    rows = rng.integers(0, 256, size=(50, 34), dtype=np.uint8)
    crc = FixedLengthCrc(36).of_rows(rows)
    for r, c in zip(rows, crc, strict=True):
        assert int(c) == crc32_mpeg2(r.tobytes() + b"\0\0")


def test_kvh_test_vector_decodes_exactly() -> None:
    s = Kvh1750Codec().decode(VECTOR)
    f32 = np.float32
    assert s.counter == 61
    assert s.status == 0x77
    assert s.temperature == 40.0
    # The values of docs/formats.md section 10 are rounded to 5 significant digits; the
    # floats are exact f32.
    np.testing.assert_allclose(s.gyro, [2.0196e-5, 5.1599e-5, -1.3111e-5], rtol=5e-5)
    np.testing.assert_allclose(s.accel, [-1.0019, -0.0034950, 0.0021090], rtol=5e-5)
    assert s.gyro[0] == float(np.frombuffer(bytes.fromhex("37a96a6e"), ">f4")[0])
    assert s.accel[2] == float(f32(np.frombuffer(bytes.fromhex("3b0a37ac"), ">f4")[0]))
    assert Kvh1750Codec().encode(s) == VECTOR


def test_kvh_rejects_bad_packets_with_clear_errors() -> None:
    codec = Kvh1750Codec()
    bad = bytearray(VECTOR)
    bad[10] ^= 1
    with pytest.raises(ValueError, match="CRC"):
        codec.decode(bytes(bad))
    with pytest.raises(ValueError, match="36 bytes"):
        codec.decode(VECTOR[:30])
    with pytest.raises(ValueError, match="header"):
        codec.decode(b"\0" + VECTOR[1:])


def _batch(n: int, codec_ok: int, seed: int = 0) -> SampleBatch:
    rng = np.random.default_rng(seed)
    return SampleBatch(
        counter=np.arange(n),
        status=np.full(n, codec_ok),
        gyro=rng.normal(0, 1e-4, (n, 3)),
        accel=rng.normal(0, 1e-2, (n, 3)),
        temperature=np.full(n, 31.0),
    )


def test_kvh_round_trip_is_float32_exact() -> None:
    codec = Kvh1750Codec()
    b = _batch(300, 0x77)
    data = codec.encode_batch(b)
    assert len(data) == 300 * 36
    rows = np.frombuffer(data, np.uint8).reshape(300, 36)
    assert codec.valid_rows(rows).all()
    d = codec.decode_batch(rows)
    np.testing.assert_array_equal(d.gyro, b.gyro.astype(np.float32))
    np.testing.assert_array_equal(d.accel, b.accel.astype(np.float32))
    np.testing.assert_array_equal(d.counter, np.arange(300) % 128)


@pytest.mark.parametrize(("gyro_output", "accel_output"), [("increment", "increment"),
                                                           ("rate", "rate")])
def test_stim300_round_trip_within_half_an_lsb(gyro_output: str, accel_output: str) -> None:
    codec = Stim300Codec(gyro_output, accel_output, 10)
    b = _batch(300, 0, seed=2)
    data = codec.encode_batch(b)
    assert len(data) == 300 * 38 and data[0] == 0x93
    rows = np.frombuffer(data, np.uint8).reshape(300, 38)
    assert codec.valid_rows(rows).all()
    d = codec.decode_batch(rows)
    assert np.max(np.abs(d.gyro - b.gyro)) <= codec.gyro_lsb / 2 + 1e-18
    assert np.max(np.abs(d.accel - b.accel)) <= codec.accel_lsb / 2 + 1e-18
    np.testing.assert_array_equal(d.counter, np.arange(300) % 256)
    assert codec.status_ok(d.status).all()
    assert math.isnan(codec.decode(data[:38]).temperature)


def test_stim300_negative_24_bit_fields_and_scale() -> None:
    codec = Stim300Codec("increment", "increment", 10)
    one_lsb_deg = 2.0**-21
    s = ImuSample(5, 0, np.radians([-one_lsb_deg, 1000 * one_lsb_deg, 0.0]),
                  np.array([-(2.0**-22), 0.0, 2.0**-12]))
    p = codec.encode(s)
    assert p[1:4] == b"\xff\xff\xff"  # -1 in 24-bit two's complement
    back = codec.decode(p)
    np.testing.assert_allclose(back.gyro, s.gyro, rtol=1e-12)
    np.testing.assert_allclose(back.accel, s.accel, rtol=1e-12)


def test_settings_validation_names_the_setting() -> None:
    s = ImuSettings.from_dict({"port": "socket://127.0.0.1:5000", "codec": "stim300"})
    assert s.baud == 921600 and s.sample_rate_hz == 1000.0 and s.effective_accel_unit == "mps2"
    with pytest.raises(ValueError, match="'codec' must be one of kvh1750, stim300"):
        ImuSettings.from_dict({"port": "/dev/ttyS0", "codec": "adis"})
    with pytest.raises(ValueError, match="unknown IMU setting"):
        ImuSettings.from_dict({"port": "/dev/ttyS0", "baudrate": 9600})
    with pytest.raises(ValueError, match="'port' is missing"):
        ImuSettings.from_dict({})
    with pytest.raises(ValueError, match="'gyro_output'"):
        ImuSettings.from_dict({"port": "/dev/ttyS0", "gyro_output": "degrees"})
    with pytest.raises(ValueError, match="velocity increments in m/s"):
        ImuSettings.from_dict({"port": "x", "codec": "stim300", "accel_unit": "g"})


def test_conversion_to_si_increments() -> None:
    rate = ImuSettings(port="x", sample_rate_hz=500.0, gyro_output="rate", accel_output="rate")
    dth, dv = rate.to_increments(np.array([[0.5, 0, 0]]), np.array([[0, 0, 1.0]]))
    np.testing.assert_allclose(dth, [[0.001, 0, 0]])
    np.testing.assert_allclose(dv, [[0, 0, 9.80665 / 500]])
    inc = ImuSettings(port="x", accel_unit="mps2", gravity_mps2=9.81)
    dth, dv = inc.to_increments(np.array([[1e-5, 0, 0]]), np.array([[0, 0, 0.0098]]))
    np.testing.assert_allclose(dv, [[0, 0, 0.0098]])
    g, a = rate.from_increments(*rate.to_increments(np.ones((1, 3)), np.ones((1, 3))))
    np.testing.assert_allclose(g, 1.0) and np.testing.assert_allclose(a, 1.0)


@pytest.mark.parametrize("codec", [Kvh1750Codec(), Stim300Codec()], ids=lambda c: c.name)
def test_framer_counts_exactly_under_corruption_and_garbage(codec: object) -> None:
    rng = np.random.default_rng(3)
    size = codec.packet_size  # type: ignore[attr-defined]
    data = bytearray(codec.encode_batch(_batch(400, codec.all_ok_status)))  # type: ignore[attr-defined]
    for k in (10, 11, 12, 200):  # three consecutive corrupted packets and one more
        data[k * size + size // 2] ^= 0x5A
    junk = bytes(b for b in rng.integers(0, 256, 200, dtype=np.uint8).tobytes()
                 if b != codec.header[0])[:77]  # type: ignore[attr-defined]
    cut = 300 * size
    data = bytes(junk) + data[:cut] + junk + data[cut:]
    framer = Framer(codec)  # type: ignore[arg-type]
    got, crc_before = [], []
    for i in range(0, len(data), 501):  # arbitrary read sizes split packets and headers
        rows, before = framer.feed(data[i : i + 501])
        got.append(rows)
        crc_before.append(before)
    rows = np.concatenate(got)
    before = np.concatenate(crc_before)
    assert len(rows) == 396
    assert framer.counts.crc_errors == 4
    assert framer.counts.garbage_bytes == 2 * 77 + 4 * size
    assert framer.counts.resyncs == 3  # the leading junk is the first sync, not a resync
    assert before.sum() == 4 and before[10] == 3
    counters = codec.decode_batch(rows).counter  # type: ignore[attr-defined]
    assert 10 not in counters[:20] and 13 in counters[:20]
