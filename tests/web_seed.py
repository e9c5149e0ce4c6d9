"""Data for the web tests and the page benchmark: runs stored the way the runner stores them.

`seed_simulated_run` simulates a unit (station.sim.physics), processes it with the real
pipeline and writes run, sequences, raw chunks, events and coefficient set through the
store functions, so pages read real, consistent data. `seed_bulk` writes many runs quickly
with direct inserts, for the "10,000 runs" page benchmark.
"""

from __future__ import annotations

import json
import random
from typing import Any

import numpy as np

from station.config import load_profile
from station.sim.physics.scenario import ScenarioConfig, simulate_run
from station.srt.params import PARAM_NAMES
from station.srt.pipeline import ProcessingOptions, SequenceData, process
from station.store import Database
from station.store import events as store_events
from station.store import raw as store_raw
from station.store import runs as store_runs

SHORT_SEQUENCES = ("1", "2", "3", "1a", "2a", "3a", "4", "5", "6", "7", "8", "9", "10",
                   "11", "12", "13", "14")


def seed_simulated_run(
    db: Database, serial: str = "SN-0001", *, seed: int = 1, operator: str = "olga",
    sample_rate_hz: float = 100.0, window_s: float = 2.0,
) -> int:
    """One finished run of a simulated tactical unit; returns the run id."""
    profile = load_profile()
    cfg = ScenarioConfig(grade="tactical", seed=seed, sample_rate_hz=sample_rate_hz,
                         window_s=window_s, settle_s=0.5, rate_dps=90.0, accel_dps2=360.0,
                         serial=serial)
    rec, truth = simulate_run(cfg)
    data = [SequenceData(key=s.key, spec=s.spec, t=s.t, dtheta=s.dtheta, dv=s.dv,
                         start_window_s=s.start_window_s, end_window_s=s.end_window_s,
                         rate_dps=s.rate_dps) for s in rec.sequences]
    result = process(data, rec.site, ProcessingOptions())
    site = {"latitude_deg": rec.site.latitude_deg, "height_m": rec.site.height_m,
            "fixture_heading_deg": rec.site.fixture_heading_deg,
            "gravity_mps2": rec.site.gravity_mps2}
    with db.write() as conn:
        run_id = store_runs.create_run(conn, store_runs.NewRun(
            serial=serial, model="TAC-100", station_name="bench-1", site=site,
            operator=operator, profile_name=profile.name, profile_version=profile.version,
            profile=profile.as_dict(), profile_sha256=profile.sha256(),
            sample_rate_hz=sample_rate_hz, software_version="test", config_hash="0" * 64,
            sim_truth=json.loads(json.dumps(truth, default=float)),
        ))
        unit_id = conn.execute("SELECT unit_id FROM runs WHERE id = ?", (run_id,)).fetchone()[0]
    meas = {m.key: m for m in result.measurements}
    chunk = int(sample_rate_hz)  # about one second per chunk, as the runner writes them
    first_index = 0
    for pos, s in enumerate(rec.sequences):
        with db.write() as conn:
            seq_row = store_runs.start_sequence(
                conn, run_id, phase="calibration", seq_key=s.key, seq_id=s.spec.id or s.key,
                position=pos, attempt=1, spec={**s.spec.as_dict(), "rate_dps": s.rate_dps})
        for i in range(0, len(s.t), chunk):
            sl = slice(i, i + chunk)
            n = len(s.t[sl])
            with db.write() as conn:
                store_raw.add_chunk(
                    conn, run_id=run_id, phase="calibration", seq_key=s.key, attempt=1,
                    first_sample_index=first_index + i, t=s.t[sl], dtheta=s.dtheta[sl],
                    dv=s.dv[sl], counter=np.arange(i, i + n) % 128,
                    status=np.full(n, 0x77))
        first_index += len(s.t)
        m = meas[s.key].as_dict()
        with db.write() as conn:
            store_runs.end_sequence(
                conn, seq_row, status="ok",
                windows=(*s.start_window_s, *s.end_window_s),
                measurements={k: v for k, v in m.items() if k != "quality"},
                quality=m.get("quality", {}))
            store_events.add_event(conn, run_id=run_id, kind="sequence",
                                   message=f"sequence {s.key} done", sample_index=first_index)
    limits = profile.limits
    passed = all(
        (lim.max_abs is None or abs(result.errors[n]) <= lim.max_abs)
        and (lim.max_sigma is None or (result.sigma.get(n) or 0.0) <= lim.max_sigma)
        for n, lim in limits.items())
    with db.write() as conn:
        store_runs.add_coefficient_set(
            conn, unit_id=unit_id, run_id=run_id, kind="solved",
            values=result.coefficients.as_dict(), errors=result.errors,
            sigma={k: v for k, v in result.sigma.items() if v is not None},
            passed=passed)
        store_runs.finish_run(conn, run_id, outcome="PASS" if passed else "FAIL",
                              reasons=[] if passed else ["coefficients outside limits"],
                              duration_s=float(first_index / sample_rate_hz),
                              result=result.as_dict())
    return run_id


def _errors(rng: random.Random) -> tuple[dict[str, float], dict[str, float]]:
    errors = {n: rng.gauss(0.0, 2e-4) for n in PARAM_NAMES}
    sigma = {n: abs(rng.gauss(1e-6, 2e-7)) for n in PARAM_NAMES}
    return errors, sigma


def seed_bulk(db: Database, n_runs: int = 10_000, n_units: int = 2_500, seed: int = 7) -> None:
    """`n_runs` finished runs over `n_units` units, each with 17 sequence results, a few
    events and a solved coefficient set (no raw data), written in a few big transactions."""
    rng = random.Random(seed)
    profile = load_profile()
    body = json.dumps(profile.as_dict())
    with db.write() as conn:
        conn.executemany("INSERT OR IGNORE INTO units (serial, model) VALUES (?, ?)",
                         [(f"BK-{i:05d}", f"M{i % 4}") for i in range(n_units)])
        unit_ids = [r[0] for r in conn.execute("SELECT id FROM units WHERE serial LIKE 'BK-%'")]
        limits_id = store_runs.ensure_limits_version(
            conn, profile.name, profile.version, profile.as_dict(), profile.sha256())
    done = 0
    while done < n_runs:
        batch = min(1000, n_runs - done)
        with db.write() as conn:
            for k in range(batch):
                i = done + k
                unit_id = unit_ids[i % len(unit_ids)]
                day = 1 + (i * 28) // n_runs
                started = f"2026-11-{day:02d}T{(i % 24):02d}:{(i % 60):02d}:00.000Z"
                outcome = "FAIL" if rng.random() < 0.1 else "PASS"
                errors, sigma = _errors(rng)
                result: dict[str, Any] = {"errors": errors, "sigma": sigma, "iterations": 3,
                                          "residual_rms_mps2": 1e-6, "sequences": []}
                run_id = conn.execute(
                    "INSERT INTO runs (unit_id, operator, profile_name, profile_version, profile,"
                    " site, sample_rate_hz, status, outcome, reasons, started_at, ended_at,"
                    " duration_s, software_version, config_hash, limits_version_id, result)"
                    " VALUES (?, 'olga', ?, ?, ?, ?, 1000, 'finished', ?, ?, ?, ?, 900, 'bench',"
                    " ?, ?, ?)",
                    (unit_id, profile.name, profile.version, body,
                     json.dumps({"latitude_deg": 45.0}), outcome,
                     json.dumps([] if outcome == "PASS" else ["kxx outside limits"]), started,
                     started, "0" * 64, limits_id, json.dumps(result)),
                ).lastrowid
                conn.executemany(
                    "INSERT INTO sequence_results (run_id, seq_key, seq_id, position, attempt,"
                    " status, spec, measurements, quality) VALUES (?, ?, ?, ?, 1, 'ok', '{}',"
                    " ?, '{\"gyro_noise\": 1e-6}')",
                    [(run_id, f"s{p}", sid, p,
                      json.dumps({"dA_H_mps2": [1e-5, 2e-5, 0.0], "down_start_mps2": 0.0,
                                  "down_end_mps2": 0.0}))
                     for p, sid in enumerate(SHORT_SEQUENCES)])
                conn.executemany(
                    "INSERT INTO events (run_id, kind, message) VALUES (?, 'state', ?)",
                    [(run_id, m) for m in ("started", "sequences done", "solved")])
                conn.execute(
                    'INSERT INTO coefficient_sets (unit_id, run_id, kind, "values", errors,'
                    " sigma, passed, created_at) VALUES (?, ?, 'solved', '{}', ?, ?, ?, ?)",
                    (unit_id, run_id, json.dumps(errors), json.dumps(sigma),
                     int(outcome == "PASS"), started))
        done += batch
