"""Existing databases converted to raw data stored once (`srt-station db upgrade`).

    report = repack(db, on_samples=bar.advance)   # run by run; call again to resume

The first format stored each chunk twice: the decoded arrays as float64 .npz and the
packets beside them (codec 'npz' with `packets`). Migration 0009 cannot convert them in
SQL, so this data migration does, one run per write transaction: it finds the IMU
settings that decode the run's packets to exactly the stored arrays (the first format did
not store them; `infer_decoding` tries the settings a station can have, the previous
chunk's first), rewrites each chunk as 'zstd-packets' (station.store.raw), and compares
the SHA-256 of the run's recording file (the bytes of the download, `db export` and the
fleet push) before and after, inside the same transaction: a run whose digest would change
is rolled back and reported. An interruption (Ctrl-C, a crash, a full disk) rolls back
the run being converted; the runs committed before stay converted, and the next call
goes on with the rest. A chunk whose packets decode to its arrays under no setting tried
keeps the first format (readable as before) and is counted in the report. At the end
VACUUM gives the freed pages back to the file system (and sets auto_vacuum incremental
so that later deletions can give space back without rewriting the file).
"""

from __future__ import annotations

import hashlib
import itertools
import sqlite3
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from station.imu.packets import decode_packets
from station.imu.settings import ACCEL_UNITS, OUTPUTS, ImuSettings
from station.imu.stim300 import ACCEL_LSB
from station.recording import recording_to_bytes
from station.store import raw as raw_store
from station.store.db import Database
from station.store.stored_run import StoredRunDataError, StoredRunError, stored_run

#: first-format chunks: decoded arrays and the packets beside them
_FIRST_FORMAT = f"codec = '{raw_store.CODEC_ARRAYS}' AND packets IS NOT NULL"


class RepackError(Exception):
    """A run's recording would change by the conversion: it was left as it was."""


@dataclass
class Report:
    runs: int = 0  # runs converted
    chunks: int = 0  # chunks converted
    kept: int = 0  # chunks left in the first format (no setting decodes them exactly)
    failed: list[str] = field(default_factory=list)  # runs rolled back, and why
    bytes_before: int = 0  # database file (with its WAL) before and after
    bytes_after: int = 0


def pending(conn: sqlite3.Connection) -> tuple[list[int], int]:
    """The runs with first-format chunks, and their samples."""
    runs = [int(r[0]) for r in conn.execute(
        f"SELECT DISTINCT run_id FROM raw_chunks WHERE {_FIRST_FORMAT} ORDER BY run_id")]
    samples = conn.execute(f"SELECT COALESCE(SUM(n), 0) FROM raw_chunks WHERE {_FIRST_FORMAT}"
                           ).fetchone()[0]
    return runs, int(samples)


def repack(db: Database, *, on_samples: Callable[[float], None] | None = None,
           vacuum: bool = True) -> Report:
    """Convert every first-format run (see the module docstring)."""
    report = Report(bytes_before=file_bytes(db.path))
    with db.read() as conn:
        runs, _ = pending(conn)
    for run_id in runs:
        try:
            converted, kept = repack_run(db, run_id, on_samples)
        except RepackError as e:
            report.failed.append(str(e))
            continue
        report.runs += 1
        report.chunks += converted
        report.kept += kept
    if vacuum and report.chunks:
        db.vacuum()
    report.bytes_after = file_bytes(db.path)
    return report


def repack_run(db: Database, run_id: int,
               on_samples: Callable[[float], None] | None = None) -> tuple[int, int]:
    """Convert one run in one transaction; (chunks converted, chunks kept as they were)."""
    with db.write() as conn:
        before = recording_sha256(conn, run_id)
        rate = conn.execute("SELECT sample_rate_hz FROM runs WHERE id = ?",
                            (run_id,)).fetchone()[0]
        rows = conn.execute(
            "SELECT id, first_sample_index, n, arrays, packets FROM raw_chunks "
            f"WHERE run_id = ? AND {_FIRST_FORMAT} ORDER BY id", (run_id,)).fetchall()
        converted = kept = 0
        hint: ImuSettings | None = None
        for r in rows:
            arrays = raw_store.decode_arrays(r["arrays"])
            packets, first = bytes(r["packets"]), int(r["first_sample_index"])
            settings = infer_decoding(packets, int(r["n"]), first, arrays, rate, hint)
            if settings is None:
                kept += 1
            else:
                hint = settings
                decoding, blob = raw_store.packed_chunk(settings, packets, first, arrays)
                conn.execute("UPDATE raw_chunks SET codec = ?, arrays = NULL, packets = ?, "
                             "decoding = ? WHERE id = ?",
                             (raw_store.CODEC_PACKETS, blob, decoding, r["id"]))
                converted += 1
            if on_samples is not None:
                on_samples(float(r["n"]))
        after = recording_sha256(conn, run_id)
        if after != before:
            raise RepackError(f"run {run_id}: its recording's SHA-256 would change "
                              f"({before} -> {after}); left in the first format")
    return converted, kept


def recording_sha256(conn: sqlite3.Connection, run_id: int) -> str | None:
    """SHA-256 of the run's recording file as the station serves it; None when the run has
    no complete raw data; 'damaged: ...' when they cannot be read (compared as they are)."""
    try:
        body = recording_to_bytes(stored_run(conn, run_id).recording())
    except StoredRunDataError as e:
        return f"damaged: {e}"
    except StoredRunError:
        return None
    return hashlib.sha256(body).hexdigest()


def infer_decoding(packets: bytes, n: int, first: int, arrays: dict[str, np.ndarray],
                   rate: float | None, hint: ImuSettings | None) -> ImuSettings | None:
    """Settings under which `packets` decode to exactly `arrays`; None if none tried do."""
    if not rate or n <= 0 or len(packets) % n:
        return None
    size = len(packets) // n
    tried = [hint] if hint is not None else []
    for settings in itertools.chain(tried, _candidates(size, float(rate))):
        if settings.make_codec().packet_size != size:
            continue
        if _decodes_to(settings, packets, first, arrays):
            return settings
        # A device scaled by another g than the standard: the ratio tells which.
        if settings.effective_accel_unit == "g":
            for g in _gravity_guesses(settings, packets, first, arrays):
                other = replace(settings, gravity_mps2=g)
                if _decodes_to(other, packets, first, arrays):
                    return other
    return None


def _candidates(size: int, rate: float) -> Iterator[ImuSettings]:
    outputs = list(itertools.product(OUTPUTS, OUTPUTS))
    if size == 36:
        for (gyro, accel), unit in itertools.product(outputs, (None, *ACCEL_UNITS)):
            yield from _valid(codec="kvh1750", sample_rate_hz=rate, gyro_output=gyro,
                              accel_output=accel, accel_unit=unit)
    elif size in (38, 40):
        termination = "none" if size == 38 else "crlf"
        for (gyro, accel), g_range in itertools.product(outputs, ACCEL_LSB):
            yield from _valid(codec="stim300", sample_rate_hz=rate, gyro_output=gyro,
                              accel_output=accel, accel_range_g=g_range,
                              termination=termination)


def _valid(**kw: object) -> Iterator[ImuSettings]:
    try:
        yield ImuSettings(port="stored-packets", **kw)  # type: ignore[arg-type]
    except ValueError:
        return


def _decodes_to(settings: ImuSettings, packets: bytes, first: int,
                arrays: dict[str, np.ndarray]) -> bool:
    got = decode_packets(settings, packets, first)
    return all(np.array_equal(g, arrays[k]) for g, k in
               zip(got, ("t", "dtheta", "dv", "counter", "status"), strict=True))


def _gravity_guesses(settings: ImuSettings, packets: bytes, first: int,
                     arrays: dict[str, np.ndarray]) -> list[float]:
    unit_g = replace(settings, gravity_mps2=9.8)
    _, _, dv1, _, _ = decode_packets(unit_g, packets, first)
    i = np.unravel_index(np.argmax(np.abs(dv1)), dv1.shape)
    if dv1[i] == 0:
        return []
    g = float(arrays["dv"][i] / dv1[i] * 9.8)
    return [x for x in (g, float(np.nextafter(g, 0)), float(np.nextafter(g, 20)))
            if 9.7 < x < 9.9]


def file_bytes(path: str) -> int:
    """The database file and its WAL, bytes."""
    return sum(p.stat().st_size for p in (Path(path), Path(path + "-wal")) if p.exists())
