"""CRC-32/MPEG-2 (poly 0x04C11DB7, init 0xFFFFFFFF, not reflected, no final xor).

`zlib.crc32` is the reflected CRC-32 with a final xor: a different checksum. Two forms:
`crc32_mpeg2(data)` for one message (table-driven, byte at a time), and `FixedLengthCrc`
for many messages of one length at once. The CRC is affine in the message bits, so for a
fixed length L it is `C0 ^ T[0][b0] ^ T[1][b1] ^ ... ^ T[L-1][b(L-1)]`, where `C0` is the
CRC of L zero bytes and `T[j][v]` the contribution of byte value v at position j: one
table lookup per byte and one xor-reduction, vectorised over a whole batch of packets.
"""

from __future__ import annotations

import numpy as np

POLY = 0x04C11DB7
INIT = 0xFFFFFFFF


def _byte_table() -> np.ndarray:
    table = np.zeros(256, dtype=np.uint32)
    for v in range(256):
        reg = v << 24
        for _ in range(8):
            reg = ((reg << 1) ^ POLY) if reg & 0x80000000 else (reg << 1)
            reg &= 0xFFFFFFFF
        table[v] = reg
    return table


TABLE = _byte_table()
_TABLE_LIST = [int(x) for x in TABLE]


def crc32_mpeg2(data: bytes | bytearray | memoryview, init: int = INIT) -> int:
    """CRC-32/MPEG-2 of `data`; `crc32_mpeg2(b"123456789") == 0x0376E6E7`."""
    reg = init
    table = _TABLE_LIST
    for b in bytes(data):
        reg = ((reg << 8) & 0xFFFFFFFF) ^ table[(reg >> 24) ^ b]
    return reg


class FixedLengthCrc:
    """CRC-32/MPEG-2 of many messages of `length` bytes at once.

    `length` is the CRC's message length; a message shorter than that is treated as
    followed by zero bytes (the STIM300 pads its datagram with zero bytes to a multiple of
    four before the CRC), so `of_rows` accepts rows of up to `length` columns.
    """

    def __init__(self, length: int) -> None:
        self.length = length
        self.c0 = np.uint32(crc32_mpeg2(bytes(length)))
        # tables[j][v]: linear part of the CRC of byte v at position j, zeros elsewhere.
        tables = np.zeros((length, 256), dtype=np.uint32)
        reg = TABLE.copy()  # byte v at the last position
        tables[length - 1] = reg
        for j in range(length - 2, -1, -1):
            reg = ((reg << np.uint32(8)) & np.uint32(0xFFFFFFFF)) ^ TABLE[reg >> np.uint32(24)]
            tables[j] = reg
        self._flat = tables.ravel()
        self._offsets = np.arange(length, dtype=np.intp) * 256

    def of_rows(self, rows: np.ndarray) -> np.ndarray:
        """CRCs of each row of `rows`, shape (n, m) uint8 with m <= length; (n,) uint32."""
        m = rows.shape[1]
        looked_up = self._flat[rows.astype(np.intp) + self._offsets[:m]]
        return np.bitwise_xor.reduce(looked_up, axis=1) ^ self.c0
