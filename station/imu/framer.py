"""Packet framing: cut a byte stream into valid packets, resynchronising after garbage.

While in sync, everything that arrived is checked as a batch of aligned packets (header
and CRC, vectorised). At the first bad packet the framer loses sync and searches: find
the header, check the CRC of the candidate; on failure skip one byte and search again.

Counting, chosen so that the counts are exact for the faults a link really shows:
- a packet whose header is where a packet was expected (in sync, or at a whole number of
  packets after the last good one) but whose CRC fails is a CRC error;
- any other header candidate that fails its CRC is a false header (a header pattern in
  garbage or inside a corrupted packet);
- every byte not part of a valid packet is a garbage byte (so the bytes of a corrupted
  packet count as garbage too);
- regaining sync after losing it is a resync (the first sync after `reset()` is not).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from station.imu.codec import Codec, rows_of


@dataclass
class FramerCounts:
    crc_errors: int = 0
    false_headers: int = 0
    garbage_bytes: int = 0
    resyncs: int = 0


class Framer:
    """Feed bytes, get back the valid packets as an (n, packet_size) uint8 array."""

    def __init__(self, codec: Codec) -> None:
        self.codec = codec
        self.size = codec.packet_size
        self.counts = FramerCounts()
        self._buf = bytearray()
        self._offset = 0  # stream position of _buf[0]
        self._synced = False
        self._ever_synced = False
        self._last_good_end: int | None = None  # stream position after the last good packet
        self._crc_since_last = 0

    def reset(self) -> None:
        """Forget buffered bytes and sync, for a new connection (counts are kept)."""
        self._buf.clear()
        self._synced = False
        self._ever_synced = False
        self._last_good_end = None

    def feed(self, data: bytes) -> tuple[np.ndarray, np.ndarray]:
        """Append `data`; return every complete valid packet, in order.

        Returns packets (n, size) uint8 and crc_before (n,) int64: the CRC errors seen
        between each packet and the valid packet before it.
        """
        buf = self._buf
        buf += data
        size = self.size
        header = self.codec.header
        pos = 0
        good: list[np.ndarray] = []
        crc_before: list[np.ndarray] = []

        def take(rows: np.ndarray) -> None:
            before = np.zeros(len(rows), dtype=np.int64)
            before[0] = self._crc_since_last
            self._crc_since_last = 0
            good.append(rows)
            crc_before.append(before)

        while True:
            if self._synced:
                n = (len(buf) - pos) // size
                if n == 0:
                    break
                # A bytes copy: a numpy view would pin the bytearray against `del` below.
                rows = rows_of(bytes(buf[pos : pos + n * size]), size)
                ok = self.codec.valid_rows(rows)
                if ok.all():
                    take(rows)
                    pos += n * size
                    self._last_good_end = self._offset + pos
                    break
                k = int(np.argmin(ok))  # first bad row
                if k:
                    take(rows[:k])
                    pos += k * size
                    self._last_good_end = self._offset + pos
                # A header where a packet was expected and a bad CRC is a corrupted packet;
                # no header there means garbage (or lost bytes), counted while searching.
                if self.codec.header_rows(rows[k : k + 1])[0]:
                    self._count_crc_error()
                self._synced = False
                self.counts.garbage_bytes += 1
                pos += 1
                continue
            idx = buf.find(header, pos)
            if idx < 0:
                # Keep a tail that may be the start of a header split across reads.
                keep = min(len(header) - 1, len(buf) - pos)
                self.counts.garbage_bytes += len(buf) - pos - keep
                pos = len(buf) - keep
                break
            self.counts.garbage_bytes += idx - pos
            pos = idx
            if len(buf) - pos < size:
                break
            rows = rows_of(bytes(buf[pos : pos + size]), size)
            if self.codec.valid_rows(rows)[0]:
                self._synced = True
                if self._ever_synced:
                    self.counts.resyncs += 1
                self._ever_synced = True
                continue
            at_boundary = (
                self._last_good_end is not None
                and (self._offset + pos - self._last_good_end) % size == 0
            )
            if at_boundary:
                self._count_crc_error()
            else:
                self.counts.false_headers += 1
            self.counts.garbage_bytes += 1
            pos += 1
        del buf[:pos]
        self._offset += pos
        if not good:
            return np.zeros((0, size), dtype=np.uint8), np.zeros(0, dtype=np.int64)
        if len(good) == 1:
            return good[0], crc_before[0]
        return np.concatenate(good), np.concatenate(crc_before)

    def _count_crc_error(self) -> None:
        self.counts.crc_errors += 1
        self._crc_since_last += 1
