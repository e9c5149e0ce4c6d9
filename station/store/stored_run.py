"""A stored run read back as the arrays the pipeline takes: the one reader of raw data.

    stored = read_stored_run(db, run_id)        # or stored_run(conn, run_id) on a reader
    process(stored.sequences, stored.site, options)
    save_recording(path, stored.recording())    # docs/formats.md, recording format v1

For each sequence of the phase the last attempt that completed (status 'ok') is read,
its raw chunks concatenated in sample order, with the averaging windows and the rate the
runner stored. Sequences come in the run's own order (key s<i> is the profile's i-th
sequence), which does not depend on how the schedule reordered them or on a resume. The
web and API downloads, `db export`, re-processing and the runner's own finishing all read
through here, so they see exactly the same data; what is missing or damaged raises
`StoredRunError` (or `StoredRunDataError`) with one sentence naming the run, sequence and
field.
"""

from __future__ import annotations

import json
import re
import sqlite3
from dataclasses import dataclass
from typing import Any

import numpy as np

from station.recording import Recording, SequenceRecord
from station.srt.earth import Site
from station.srt.pipeline import SequenceData
from station.srt.sequences import SequenceError, sequence_from_spec
from station.states import Phase, SequenceStatus
from station.store import raw as raw_store
from station.store.db import Database


class StoredRunError(ValueError):
    """The run has no (complete) raw data to read; the message says why."""


class StoredRunDataError(StoredRunError):
    """The stored raw data or sequence spec cannot be read: damaged, not just missing."""


@dataclass(frozen=True)
class StoredRun:
    """The raw data of one phase of a run, ready for `station.srt.pipeline.process`."""

    run_id: int
    serial: str
    site: Site
    sample_rate_hz: float
    profile: dict[str, Any]  # the profile body the run was started with
    sequences: tuple[SequenceData, ...]

    @property
    def keys(self) -> list[str]:
        return [s.key for s in self.sequences]

    def recording(self) -> Recording:
        """The run as a recording (format v1): data as the IMU delivered them."""
        return Recording(
            site=self.site, sample_rate_hz=self.sample_rate_hz, serial=self.serial,
            sequences=tuple(
                SequenceRecord(key=s.key, spec=s.spec, rate_dps=s.rate_dps,
                               start_window_s=s.start_window_s, end_window_s=s.end_window_s,
                               t=s.t, dtheta=s.dtheta, dv=s.dv)
                for s in self.sequences),
        )


def read_stored_run(db: Database, run_id: int,
                    phase: Phase = Phase.CALIBRATION) -> StoredRun:
    """`stored_run` on a reader connection of its own, in one snapshot."""
    with db.read() as conn:
        return stored_run(conn, run_id, phase)


def stored_run(conn: sqlite3.Connection, run_id: int,
               phase: Phase = Phase.CALIBRATION) -> StoredRun:
    """The raw data of `phase` of run `run_id`, read on `conn` (one snapshot)."""
    own = not conn.in_transaction
    if own:
        conn.execute("BEGIN")
    try:
        return _read(conn, run_id, phase)
    finally:
        if own:
            conn.execute("COMMIT")


def _order(key: str, position: int) -> tuple[int, int, str]:
    m = re.fullmatch(r"s(\d+)", key)
    return (int(m.group(1)), position, key) if m else (1 << 62, position, key)


def _read(conn: sqlite3.Connection, run_id: int, phase: Phase) -> StoredRun:
    run = conn.execute(
        "SELECT r.site, r.sample_rate_hz, r.profile, u.serial FROM runs r "
        "JOIN units u ON u.id = r.unit_id WHERE r.id = ?", (run_id,)).fetchone()
    if run is None:
        raise StoredRunError(f"there is no run {run_id}")
    if run["sample_rate_hz"] is None or not run["sample_rate_hz"] > 0:
        raise StoredRunError(
            f"run {run_id} has no IMU sample rate stored, so its raw data cannot be read "
            "back (the run was recorded by software that did not store it)")
    try:
        site = Site.from_dict(json.loads(run["site"]))
    except ValueError as e:
        raise StoredRunError(f"run {run_id}: its stored site is not usable: {e}") from None
    rows = conn.execute(
        "SELECT seq_key, seq_id, position, attempt, spec, start_t0, start_t1, end_t0, end_t1 "
        "FROM sequence_results WHERE run_id = ? AND phase = ? AND status = ? "
        "ORDER BY position, attempt",
        (run_id, str(phase), str(SequenceStatus.OK))).fetchall()
    last: dict[str, sqlite3.Row] = {}
    for r in rows:  # a later ok attempt of a key replaces an earlier one
        last[r["seq_key"]] = r
    if not last:
        raise StoredRunError(f"run {run_id} has no completed sequence in its {phase} pass")
    sequences = [_sequence(conn, run_id, phase, r)
                 for r in sorted(last.values(), key=lambda r: _order(r["seq_key"],
                                                                      r["position"]))]
    return StoredRun(run_id, str(run["serial"]), site, float(run["sample_rate_hz"]),
                     json.loads(run["profile"] or "{}"), tuple(sequences))


def _sequence(conn: sqlite3.Connection, run_id: int, phase: Phase,
              r: sqlite3.Row) -> SequenceData:
    key = r["seq_key"]
    where = f"run {run_id} sequence {key} attempt {r['attempt']}"
    windows = (r["start_t0"], r["start_t1"], r["end_t0"], r["end_t1"])
    if None in windows:
        raise StoredRunError(f"{where}: averaging windows not stored")
    try:
        spec = json.loads(r["spec"])
        seq = sequence_from_spec({**spec, "id": spec.get("id", r["seq_id"])})
    except (SequenceError, KeyError, TypeError, ValueError) as e:
        raise StoredRunDataError(f"{where}: stored sequence spec is not valid: {e}") from None
    rate = spec.get("rate_dps")
    if rate is None:
        raise StoredRunDataError(f"{where}: stored spec has no rate_dps")
    try:
        data = raw_store.read_chunks(conn, run_id, str(phase), key, int(r["attempt"]))
    except raw_store.RawDataError as e:
        raise StoredRunDataError(f"{where}: {e}") from None
    if data.n == 0:
        raise StoredRunError(f"{where}: no raw data stored")
    return SequenceData(
        key=key, spec=seq, t=np.asarray(data.t, dtype=np.float64),
        dtheta=np.asarray(data.dtheta, dtype=np.float64),
        dv=np.asarray(data.dv, dtype=np.float64),
        start_window_s=(float(windows[0]), float(windows[1])),
        end_window_s=(float(windows[2]), float(windows[3])), rate_dps=float(rate))
