"""The codec interface: how one IMU message format is encoded, decoded and checked.

A codec works on whole packets and on batches of packets (rows of an (n, packet_size)
uint8 array), so the reader can check and decode everything that arrived in one go.
Field values are in the device's own units as configured on the device (see
station.imu.settings for the conversion to SI increments).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class ImuSample:
    """One decoded packet.

    gyro : shape (3,), rad (increment) or rad/s (rate), IMU axes x, y, z.
    accel : shape (3,), velocity increment or acceleration in the codec's accel unit.
    temperature : degC, NaN when the format carries none.
    """

    counter: int
    status: int
    gyro: np.ndarray
    accel: np.ndarray
    temperature: float = float("nan")
    latency_us: float = float("nan")  # STIM300: sampling to transmission, us; NaN if none


@dataclass(frozen=True)
class SampleBatch:
    """Many decoded packets: counter (n,), status (n,), gyro (n, 3), accel (n, 3),
    temperature (n,), latency_us (n,) or None, in the same units as `ImuSample`."""

    counter: np.ndarray
    status: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    temperature: np.ndarray
    latency_us: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.counter)

    def sample(self, i: int) -> ImuSample:
        return ImuSample(
            counter=int(self.counter[i]),
            status=int(self.status[i]),
            gyro=self.gyro[i].copy(),
            accel=self.accel[i].copy(),
            temperature=float(self.temperature[i]),
            latency_us=float("nan") if self.latency_us is None else float(self.latency_us[i]),
        )


class Codec(Protocol):
    """One IMU message format.

    name: the settings name ("kvh1750"). packet_size: bytes per packet. header: the bytes
    every packet starts with. counter_modulus: the sequence counter counts 0 ..
    counter_modulus - 1 and wraps. all_ok_status: the status of a healthy sample.
    """

    name: str
    packet_size: int
    header: bytes
    counter_modulus: int
    all_ok_status: int

    def encode(self, sample: ImuSample) -> bytes: ...

    def encode_batch(self, batch: SampleBatch) -> bytes:
        """The packets of `batch`, concatenated."""
        ...

    def decode(self, packet: bytes) -> ImuSample:
        """Decode one packet; raises ValueError when header, length or CRC is wrong."""
        ...

    def decode_batch(self, packets: np.ndarray) -> SampleBatch:
        """Decode rows of (n, packet_size) uint8 already checked by `valid_rows`."""
        ...

    def valid_rows(self, packets: np.ndarray) -> np.ndarray:
        """(n,) bool: header right and CRC right for each row of (n, packet_size) uint8."""
        ...

    def header_rows(self, packets: np.ndarray) -> np.ndarray:
        """(n,) bool: header right for each row."""
        ...

    def status_ok(self, status: np.ndarray) -> np.ndarray:
        """(n,) bool: the status says every gyro and accelerometer sample is valid."""
        ...


def rows_of(data: bytes | bytearray | memoryview, packet_size: int) -> np.ndarray:
    """View whole packets of `data` as an (n, packet_size) uint8 array (no copy)."""
    n = len(data) // packet_size
    return np.frombuffer(data, dtype=np.uint8, count=n * packet_size).reshape(n, packet_size)


def header_match(packets: np.ndarray, header: bytes) -> np.ndarray:
    """(n,) bool: each row starts with `header`."""
    expected = np.frombuffer(header, dtype=np.uint8)
    return np.all(packets[:, : len(header)] == expected, axis=1)


def batch_of(sample: ImuSample) -> SampleBatch:
    """A batch of one sample, for codecs that encode batches."""
    return SampleBatch(
        counter=np.array([sample.counter]),
        status=np.array([sample.status]),
        gyro=np.asarray(sample.gyro, dtype=float).reshape(1, 3),
        accel=np.asarray(sample.accel, dtype=float).reshape(1, 3),
        temperature=np.array([sample.temperature], dtype=float),
        latency_us=None if np.isnan(sample.latency_us) else np.array([sample.latency_us]),
    )


def decode_one(codec: Codec, packet: bytes | bytearray | memoryview) -> ImuSample:
    """Decode one packet with `codec`; ValueError naming what is wrong."""
    packet = bytes(packet)
    size = codec.packet_size
    if len(packet) != size:
        raise ValueError(f"{codec.name} packet must be {size} bytes, got {len(packet)}")
    rows = rows_of(packet, size)
    if not codec.header_rows(rows)[0]:
        raise ValueError(
            f"{codec.name} packet starts with {packet[: len(codec.header)].hex()}, "
            f"expected header {codec.header.hex()}"
        )
    if not codec.valid_rows(rows)[0]:
        raise ValueError(f"{codec.name} packet fails its CRC-32/MPEG-2 check")
    return codec.decode_batch(rows).sample(0)


class CrcPacketCodec(ABC):
    """What every codec here shares: a fixed header, then `crc_span` bytes covered by a
    big-endian CRC-32/MPEG-2 that follows them, computed over `crc_length` bytes (the span
    and any zero padding the device adds), then an optional fixed `trailer` (a line
    termination, not covered by the CRC). Subclasses set name, packet_size, header,
    crc_span, crc_length and implement encode_batch, decode_batch and status_ok."""

    name: str
    packet_size: int
    header: bytes
    crc_span: int
    crc_length: int
    trailer: bytes = b""

    def __init__(self) -> None:
        from station.imu.crc import FixedLengthCrc

        self._crc = FixedLengthCrc(self.crc_length)

    @abstractmethod
    def encode_batch(self, batch: SampleBatch) -> bytes: ...

    @abstractmethod
    def decode_batch(self, packets: np.ndarray) -> SampleBatch: ...

    def encode(self, sample: ImuSample) -> bytes:
        return self.encode_batch(batch_of(sample))

    def header_rows(self, packets: np.ndarray) -> np.ndarray:
        return header_match(packets, self.header)

    def valid_rows(self, packets: np.ndarray) -> np.ndarray:
        end = self.crc_span
        crc = packets[:, end : end + 4].copy().view(">u4")[:, 0]
        ok = self.header_rows(packets) & (self._crc.of_rows(packets[:, :end]) == crc)
        if self.trailer:
            expected = np.frombuffer(self.trailer, dtype=np.uint8)
            ok &= np.all(packets[:, end + 4 : end + 4 + len(self.trailer)] == expected, axis=1)
        return ok

    def decode(self, packet: bytes) -> ImuSample:
        return decode_one(self, packet)  # type: ignore[arg-type]
