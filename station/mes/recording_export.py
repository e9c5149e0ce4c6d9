"""A stored run's raw data as a recording (INTERFACES.md section 1), for download.

For each sequence of the calibration pass the last attempt that completed (`status 'ok'`)
is exported, in schedule order, with its raw chunks concatenated in sample order. The
data are as the IMU delivered them (raw chunks are stored before any compensation).
"""

from __future__ import annotations

import io
import json
import sqlite3
from typing import Any

import numpy as np

from station.recording import Recording, RecordingError, SequenceRecord
from station.srt.earth import Site
from station.srt.sequences import SequenceError, sequence_from_spec


class RecordingExportError(Exception):
    """The run has no (complete) raw data to export; the message says why."""


class RecordingDataError(RecordingExportError):
    """The stored raw data or sequence spec cannot be read: damaged, not just missing."""


def _site(d: Any, run_id: int) -> Site:
    if not isinstance(d, dict) or "latitude_deg" not in d:
        raise RecordingExportError(f"run {run_id} has no site (latitude) stored")
    g = d.get("gravity_mps2")
    return Site(
        latitude_deg=float(d["latitude_deg"]),
        height_m=float(d.get("height_m", 0.0)),
        fixture_heading_deg=float(d.get("fixture_heading_deg", 0.0)),
        gravity_mps2=None if g is None else float(g),
    )


def _chunk_arrays(blob: bytes, where: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    try:
        with np.load(io.BytesIO(blob), allow_pickle=False) as z:
            return (
                np.asarray(z["t"], dtype=np.float64),
                np.asarray(z["dtheta"], dtype=np.float64),
                np.asarray(z["dv"], dtype=np.float64),
            )
    except (KeyError, ValueError, OSError) as e:
        raise RecordingDataError(f"{where}: raw chunk is not readable: {e}") from e


def recording_from_run(conn: sqlite3.Connection, run_id: int) -> Recording:
    """The recording of run `run_id`; RecordingExportError if it has no complete raw data."""
    run = conn.execute(
        "SELECT r.id, r.site, r.sample_rate_hz, u.serial FROM runs r "
        "JOIN units u ON u.id = r.unit_id WHERE r.id = ?",
        (run_id,),
    ).fetchone()
    if run is None:
        raise RecordingExportError(f"there is no run {run_id}")
    if run["sample_rate_hz"] is None:
        raise RecordingExportError(f"run {run_id} has no IMU sample rate stored")
    site = _site(json.loads(run["site"]), run_id)
    attempts = conn.execute(
        "SELECT seq_key, seq_id, attempt, spec, start_t0, start_t1, end_t0, end_t1 "
        "FROM sequence_results WHERE run_id = ? AND phase = 'calibration' AND status = 'ok' "
        "ORDER BY position, attempt",
        (run_id,),
    ).fetchall()
    last: dict[str, sqlite3.Row] = {}
    for a in attempts:  # later attempts of a key replace earlier ones, order kept
        last[a["seq_key"]] = a
    if not last:
        raise RecordingExportError(f"run {run_id} has no completed sequence to export")
    seqs = []
    for key, a in last.items():
        where = f"run {run_id} sequence {key} attempt {a['attempt']}"
        if None in (a["start_t0"], a["start_t1"], a["end_t0"], a["end_t1"]):
            raise RecordingExportError(f"{where}: averaging windows not stored")
        spec = json.loads(a["spec"])
        try:
            seq = sequence_from_spec({**spec, "id": spec.get("id", a["seq_id"])})
        except (SequenceError, KeyError, TypeError, ValueError) as e:
            raise RecordingDataError(f"{where}: stored sequence spec is not valid: {e}") from e
        chunks = conn.execute(
            "SELECT codec, arrays FROM raw_chunks WHERE run_id = ? AND phase = 'calibration' "
            "AND seq_key = ? AND attempt = ? ORDER BY first_sample_index",
            (run_id, key, a["attempt"]),
        ).fetchall()
        if not chunks:
            raise RecordingExportError(f"{where}: no raw data stored")
        ts, dths, dvs = [], [], []
        for c in chunks:
            if c["codec"] != "npz" or c["arrays"] is None:
                raise RecordingExportError(
                    f"{where}: raw chunk codec {c['codec']!r} has no decoded arrays to export"
                )
            t, dth, dv = _chunk_arrays(c["arrays"], where)
            ts.append(t)
            dths.append(dth)
            dvs.append(dv)
        rate = spec.get("rate_dps")
        if rate is None:
            raise RecordingExportError(f"{where}: stored spec has no rate_dps")
        seqs.append(
            SequenceRecord(
                key=key,
                spec=seq,
                rate_dps=float(rate),
                start_window_s=(float(a["start_t0"]), float(a["start_t1"])),
                end_window_s=(float(a["end_t0"]), float(a["end_t1"])),
                t=np.concatenate(ts),
                dtheta=np.concatenate(dths),
                dv=np.concatenate(dvs),
            )
        )
    return Recording(
        site=site, sample_rate_hz=float(run["sample_rate_hz"]), serial=run["serial"],
        sequences=tuple(seqs),
    )


__all__ = ["RecordingDataError", "RecordingError", "RecordingExportError", "recording_from_run"]
