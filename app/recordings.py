"""A stored run as a recording: the raw data of each sequence's accepted attempt.

The recording is what the station downloads (INTERFACES.md section 1) and what
re-processing reads, so both see exactly the data the run used.
"""

from __future__ import annotations

import sqlite3
from typing import Any

import numpy as np

from app import queries
from station.recording import Recording, SequenceRecord
from station.srt.earth import Site
from station.srt.pipeline import SequenceData
from station.srt.sequences import sequence_from_spec
from station.store import Database
from station.store import raw as store_raw


class NoRecording(Exception):
    """The run has no complete sequence to export (aborted early, or still at the start)."""


def accepted_attempts(
    conn: sqlite3.Connection, run_id: int, phase: str = "calibration"
) -> list[dict[str, Any]]:
    """The last successful attempt of each sequence, in schedule order."""
    best: dict[str, dict[str, Any]] = {}
    for s in queries.sequence_results(conn, run_id):
        if s["phase"] == phase and s["status"] == "ok":
            best[s["seq_key"]] = s  # ordered by attempt: the last one wins
    return sorted(best.values(), key=lambda s: s["position"])


def _site(d: dict[str, Any]) -> Site:
    return Site(
        latitude_deg=float(d["latitude_deg"]),
        height_m=float(d.get("height_m", 0.0)),
        fixture_heading_deg=float(d.get("fixture_heading_deg", 0.0)),
        gravity_mps2=None if d.get("gravity_mps2") is None else float(d["gravity_mps2"]),
    )


def run_recording(db: Database, run_id: int) -> Recording:
    with db.read() as conn:
        run = queries.run(conn, run_id)
        if run is None:
            raise NoRecording(f"There is no run {run_id}.")
        attempts = accepted_attempts(conn, run_id)
    if not attempts:
        raise NoRecording(f"Run {run_id} has no completed sequence, so there is no recording.")
    if not run["site"] or "latitude_deg" not in run["site"]:
        raise NoRecording(f"Run {run_id} has no site recorded; it cannot be exported.")
    sequences = []
    for s in attempts:
        data = store_raw.read_sequence(db, run_id, "calibration", s["seq_key"], s["attempt"])
        spec = s["spec"]
        sequences.append(SequenceRecord(
            key=s["seq_key"],
            spec=sequence_from_spec(spec),
            rate_dps=float(spec.get("rate_dps", 0.0)),
            start_window_s=(float(s["start_t0"]), float(s["start_t1"])),
            end_window_s=(float(s["end_t0"]), float(s["end_t1"])),
            t=np.asarray(data.t, dtype=np.float64),
            dtheta=np.asarray(data.dtheta, dtype=np.float64),
            dv=np.asarray(data.dv, dtype=np.float64),
        ))
    rate = float(run["sample_rate_hz"] or 0.0)
    if rate <= 0:
        t = sequences[0].t
        rate = float(1.0 / np.median(np.diff(t))) if len(t) > 1 else 1.0
    return Recording(site=_site(run["site"]), sample_rate_hz=rate, serial=run["serial"],
                     sequences=tuple(sequences))


def sequence_data(rec: Recording) -> list[SequenceData]:
    return [
        SequenceData(key=s.key, spec=s.spec, t=s.t, dtheta=s.dtheta, dv=s.dv,
                     start_window_s=s.start_window_s, end_window_s=s.end_window_s,
                     rate_dps=s.rate_dps)
        for s in rec.sequences
    ]


def decimated_rates(
    t: np.ndarray, dtheta: np.ndarray, dv: np.ndarray, max_points: int = 1500
) -> dict[str, list]:
    """Angular rate (deg/s) and specific force (m/s^2) averaged over blocks, at most
    `max_points` per series: block means keep the signal's level, unlike picking every
    k-th sample, which would alias the noise."""
    n = len(t)
    if n < 2:
        return {"t": [], "gyro": [[], [], []], "accel": [[], [], []]}
    dt = np.diff(t, prepend=t[0] - np.median(np.diff(t)))
    k = max(1, int(np.ceil(n / max_points)))
    m = n // k
    if m == 0:
        k, m = 1, n
    sl = slice(0, m * k)
    tb = t[sl].reshape(m, k)[:, -1]
    dtb = dt[sl].reshape(m, k).sum(axis=1)
    rate = np.degrees(dtheta[sl].reshape(m, k, 3).sum(axis=1) / dtb[:, None])
    force = dv[sl].reshape(m, k, 3).sum(axis=1) / dtb[:, None]
    return {
        "t": np.round(tb - t[0], 4).tolist(),
        "gyro": [np.round(rate[:, i], 6).tolist() for i in range(3)],
        "accel": [np.round(force[:, i], 6).tolist() for i in range(3)],
    }
