"""Raw IMU data chunks: written as they arrive (about one second each), read back whole.

A chunk holds consecutive samples of one attempt at one sequence, contiguous on the
sample clock (the recorder splits chunks at gaps), with its first sample index, its
count `n` and the link statistics (`missing`, `crc_errors`) in columns. The data are
stored once, in one of two codecs (docs/formats.md, raw chunks):

- 'zstd-packets': the packets exactly as received, byte planes transposed (byte j of
  every packet, then byte j + 1: the shuffle filter of HDF5 and Blosc) and compressed by
  zstd level 1, with the IMU settings that decode them (`decoding`, JSON). The arrays
  are derived on read by the reader's own decoding (station.imu.packets). About 21
  bytes per KVH sample instead of 36 + 72 as float64 arrays beside the packets.
- 'npz': decoded arrays only, an .npz of t (n,), dtheta (n, 3), dv (n, 3), counter (n,),
  status (n,) float64/int64, for data that have no packets (simulated recordings stored
  by tests and tools). Chunks of the first format (arrays and the packets beside them)
  carry this codec too until `srt-station db upgrade` converts them (station.store.repack).

One chunk, one transaction: a crash loses at most the chunk being filled. The
compression runs where `add_chunk` runs: in the database's writer thread.
"""

from __future__ import annotations

import io
import json
import sqlite3
import threading
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import zstandard

from station.imu.codec import Codec
from station.imu.packets import decode_packets
from station.imu.settings import ImuSettings
from station.store.db import Database

CODEC_ARRAYS = "npz"
CODEC_PACKETS = "zstd-packets"
#: zstd's fastest standard level: 67 ns per KVH sample, and higher levels gain < 1 %
#: on transposed packets (docs/formats.md, raw chunks, has the measurements).
ZSTD_LEVEL = 1

_FIELDS = ("t", "dtheta", "dv", "counter", "status")


@dataclass(frozen=True)
class RawData:
    """The samples of one sequence attempt, in index order.

    index : (N,) int64 sample-clock indices; t : (N,) s, end of each increment;
    dtheta : (N, 3) rad; dv : (N, 3) m/s; counter, status : (N,) int64 as received.
    """

    index: np.ndarray
    t: np.ndarray
    dtheta: np.ndarray
    dv: np.ndarray
    counter: np.ndarray
    status: np.ndarray
    missing: int
    crc_errors: int

    @property
    def n(self) -> int:
        return len(self.t)


class RawDataError(ValueError):
    """A raw chunk cannot be stored or decoded (damaged, or packets that do not decode to
    the arrays they came with)."""


# -- codecs ---------------------------------------------------------------------------------


def encode_arrays(t: np.ndarray, dtheta: np.ndarray, dv: np.ndarray, counter: np.ndarray,
                  status: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.savez(
        buf, t=np.asarray(t, dtype=np.float64), dtheta=np.asarray(dtheta, dtype=np.float64),
        dv=np.asarray(dv, dtype=np.float64), counter=np.asarray(counter, dtype=np.int64),
        status=np.asarray(status, dtype=np.int64),
    )
    return buf.getvalue()


def decode_arrays(blob: bytes) -> dict[str, np.ndarray]:
    with np.load(io.BytesIO(blob), allow_pickle=False) as z:
        return {k: z[k] for k in _FIELDS}


def compress_packets(packets: bytes, packet_size: int) -> bytes:
    """Byte planes transposed, then zstd: lossless (`decompress_packets` inverts it)."""
    planes = np.frombuffer(packets, dtype=np.uint8).reshape(-1, packet_size).T
    return _compressor().compress(np.ascontiguousarray(planes).tobytes())


def decompress_packets(blob: bytes, n: int, packet_size: int) -> bytes:
    planes = _decompressor().decompress(blob, max_output_size=n * packet_size)
    if len(planes) != n * packet_size:
        raise RawDataError(f"{len(planes)} bytes of packets where {n} packets of "
                           f"{packet_size} bytes were stored")
    return np.frombuffer(planes, dtype=np.uint8).reshape(packet_size, n).T.tobytes()


_local = threading.local()


def _compressor() -> zstandard.ZstdCompressor:
    # One per thread (a zstd context is not thread-safe): in practice the writer thread's.
    c = getattr(_local, "compressor", None)
    if c is None:
        c = _local.compressor = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
    return c


def _decompressor() -> zstandard.ZstdDecompressor:
    return zstandard.ZstdDecompressor()


@lru_cache(maxsize=64)
def decoder(decoding: str) -> tuple[ImuSettings, Codec]:
    """The settings and codec named by a chunk's `decoding` JSON (a run has one)."""
    settings = ImuSettings.from_decoding(json.loads(decoding))
    return settings, settings.make_codec()


def decoding_json(settings: ImuSettings) -> str:
    return json.dumps(settings.decoding(), sort_keys=True)


def packed_chunk(imu: ImuSettings, packets: bytes, first_sample_index: int,
                 arrays: dict[str, np.ndarray]) -> tuple[str, bytes]:
    """(decoding JSON, compressed packets) of a chunk, checked: its packets decoded again
    give exactly `arrays` (t, dtheta, dv, counter, status), or RawDataError."""
    decoding = decoding_json(imu)
    settings, codec = decoder(decoding)
    try:
        derived = decode_packets(settings, packets, first_sample_index, codec)
    except ValueError as e:
        raise RawDataError(f"raw chunk from sample {first_sample_index}: {e}") from None
    for name, got in zip(_FIELDS, derived, strict=True):
        want = np.asarray(arrays[name])
        if got.shape != want.shape or not np.array_equal(got, want):
            raise RawDataError(
                f"raw chunk from sample {first_sample_index}: its packets decode to other "
                f"{name} values than the reader gave with the IMU settings {decoding}")
    return decoding, compress_packets(packets, codec.packet_size)


# -- writing and reading --------------------------------------------------------------------


def add_chunk(
    conn: sqlite3.Connection, *, run_id: int, phase: str, seq_key: str, attempt: int,
    first_sample_index: int, t: np.ndarray, dtheta: np.ndarray, dv: np.ndarray,
    counter: np.ndarray, status: np.ndarray, packets: bytes | None = None,
    imu: ImuSettings | None = None, missing: int = 0, crc_errors: int = 0,
) -> int:
    """Store one chunk: its packets ('zstd-packets', `imu` are the settings that read
    them), or without packets its arrays ('npz')."""
    n = len(t)
    if n == 0:
        raise ValueError("a raw chunk needs at least one sample")
    if packets:
        if imu is None:
            raise ValueError("packets are stored with the IMU settings that decode them")
        arrays = dict(zip(_FIELDS, (t, dtheta, dv, counter, status), strict=True))
        decoding, blob = packed_chunk(imu, packets, first_sample_index, arrays)
        values = (CODEC_PACKETS, None, blob, decoding)
    else:
        values = (CODEC_ARRAYS, encode_arrays(t, dtheta, dv, counter, status), None, None)
    return int(conn.execute(
        "INSERT INTO raw_chunks (run_id, phase, seq_key, attempt, first_sample_index, n, "
        "codec, arrays, packets, decoding, missing, crc_errors) "
        "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
        (run_id, phase, seq_key, attempt, int(first_sample_index), n, *values,
         int(missing), int(crc_errors)),
    ).lastrowid)


def read_sequence(db: Database, run_id: int, phase: str, seq_key: str, attempt: int) -> RawData:
    """All chunks of one attempt, concatenated in sample order (gaps stay gaps)."""
    with db.read() as conn:
        return read_chunks(conn, run_id, phase, seq_key, attempt)


def chunk_arrays(row: sqlite3.Row) -> dict[str, np.ndarray]:
    """t, dtheta, dv, counter, status of one raw_chunks row (columns first_sample_index,
    n, codec, arrays, packets, decoding), whichever codec stored it."""
    first = row["first_sample_index"]
    try:
        if row["codec"] == CODEC_PACKETS:
            settings, codec = decoder(row["decoding"])
            packets = decompress_packets(row["packets"], row["n"], codec.packet_size)
            return dict(zip(_FIELDS, decode_packets(settings, packets, first, codec),
                            strict=True))
        if row["codec"] == CODEC_ARRAYS and row["arrays"] is not None:
            return decode_arrays(row["arrays"])
    except (KeyError, ValueError, TypeError, OSError, EOFError, zstandard.ZstdError) as e:
        raise RawDataError(f"raw chunk is not readable (the one from sample {first}): "
                           f"{e}") from None
    raise RawDataError(f"raw chunk codec {row['codec']!r} (the one from sample {first}) is "
                       "not known to this software, or has no data: use the software that "
                       "stored it")


def read_chunks(conn: sqlite3.Connection, run_id: int, phase: str, seq_key: str,
                attempt: int) -> RawData:
    """`read_sequence` on a connection the caller holds (e.g. inside one snapshot)."""
    rows = conn.execute(
        "SELECT first_sample_index, n, codec, arrays, packets, decoding, missing, crc_errors "
        "FROM raw_chunks WHERE run_id = ? AND phase = ? AND seq_key = ? AND attempt = ? "
        "ORDER BY first_sample_index",
        (run_id, phase, seq_key, attempt),
    ).fetchall()
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("index", *_FIELDS)}
    missing = crc = 0
    for r in rows:
        a = chunk_arrays(r)
        parts["index"].append(r["first_sample_index"] + np.arange(r["n"], dtype=np.int64))
        for k in _FIELDS:
            parts[k].append(a[k])
        missing += r["missing"]
        crc += r["crc_errors"]
    if not rows:
        return RawData(np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)),
                       np.zeros(0, np.int64), np.zeros(0, np.int64), 0, 0)
    return RawData(*(np.concatenate(parts[k]) for k in ("index", *_FIELDS)), missing, crc)


def chunk_count(db: Database, run_id: int) -> int:
    row = db.query_one("SELECT count(*) FROM raw_chunks WHERE run_id = ?", (run_id,))
    return int(row[0]) if row else 0


class RawDataMissing(Exception):
    """A sequence attempt would be stored complete without all its raw data."""


def require_stored(conn: sqlite3.Connection, run_id: int, phase: str, seq_key: str,
                   attempt: int, end_index: int, expected: int) -> None:
    """Raise unless the attempt's chunks hold `expected` samples before `end_index`: run
    in the transaction that stores the attempt as complete, so none is stored complete
    while some of its raw data are not durable (a write that failed, a full disk)."""
    have = conn.execute(
        "SELECT COALESCE(SUM(MIN(n, ? - first_sample_index)), 0) FROM raw_chunks "
        "WHERE run_id = ? AND phase = ? AND seq_key = ? AND attempt = ? "
        "AND first_sample_index < ?",
        (end_index, run_id, phase, seq_key, attempt, end_index)).fetchone()[0]
    if have != expected:
        raise RawDataMissing(
            f"run {run_id} sequence {seq_key} attempt {attempt}: {have} of its {expected} "
            "raw samples are stored; the attempt is not stored complete")
