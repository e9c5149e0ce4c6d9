"""KVH 1750/1775 "format A" message (docs/formats.md section 10).

36 bytes, big-endian: header 0xFE81FF55; gyro x, y, z (f32, rad increment or rad/s by
device setting); accel x, y, z (f32, g units: velocity increment in g*s or acceleration
in g); status (u8: bits 0-2 gyro x/y/z valid, bits 4-6 accel x/y/z valid); sequence
counter (u8, 0-127); temperature (i16, whole degC); CRC-32/MPEG-2 of bytes 0-31 (u32).
"""

from __future__ import annotations

import numpy as np

from station.imu.codec import CrcPacketCodec, SampleBatch

HEADER = bytes.fromhex("fe81ff55")
PACKET_DTYPE = np.dtype(
    [
        ("header", ">u4"),
        ("gyro", ">f4", (3,)),
        ("accel", ">f4", (3,)),
        ("status", "u1"),
        ("counter", "u1"),
        ("temperature", ">i2"),
        ("crc", ">u4"),
    ]
)
assert PACKET_DTYPE.itemsize == 36


class Kvh1750Codec(CrcPacketCodec):
    """KVH 1750/1775 format A; accel fields are in g units (see ImuSettings.accel_unit)."""

    name = "kvh1750"
    packet_size = 36
    header = HEADER
    crc_span = 32
    crc_length = 32
    counter_modulus = 128
    all_ok_status = 0x77
    native_accel_unit = "g"

    def encode_batch(self, batch: SampleBatch) -> bytes:
        n = len(batch)
        out = np.zeros(n, dtype=PACKET_DTYPE)
        out["header"] = int.from_bytes(HEADER, "big")
        out["gyro"] = batch.gyro
        out["accel"] = batch.accel
        out["status"] = batch.status
        out["counter"] = np.asarray(batch.counter) % self.counter_modulus
        temp = np.nan_to_num(np.asarray(batch.temperature, dtype=float), nan=0.0)
        out["temperature"] = np.round(temp).astype(np.int16)
        rows = out.view(np.uint8).reshape(n, 36)
        out["crc"] = self._crc.of_rows(rows[:, :32])
        return out.tobytes()

    def decode_batch(self, packets: np.ndarray) -> SampleBatch:
        rec = np.ascontiguousarray(packets).view(PACKET_DTYPE)[:, 0]
        return SampleBatch(
            counter=rec["counter"].astype(np.int64),
            status=rec["status"].astype(np.int64),
            gyro=rec["gyro"].astype(np.float64),
            accel=rec["accel"].astype(np.float64),
            temperature=rec["temperature"].astype(np.float64),
        )

    def status_ok(self, status: np.ndarray) -> np.ndarray:
        return (np.asarray(status) & 0x77) == 0x77

