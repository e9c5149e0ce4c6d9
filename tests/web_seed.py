"""Data for the web tests and the page benchmark: runs stored the way the runner stores them.

`seed_simulated_run` stores a simulated unit's run as the runner does
(tests/stored_runs.py), so pages read real, consistent data. `seed_bulk` writes many runs
quickly with direct inserts, for the "10,000 runs" page benchmark, each with a verdict
table made by station.verdict's judge, as the runner stores them.
"""

from __future__ import annotations

import json
import random
from types import SimpleNamespace
from typing import Any

from station.config import load_profile
from station.sim.physics.scenario import ScenarioConfig
from station.srt.params import PARAM_NAMES
from station.store import Database
from station.store import runs as store_runs
from station.verdict import judge
from tests.stored_runs import store_simulated_run

SHORT_SEQUENCES = ("1", "2", "3", "1a", "2a", "3a", "4", "5", "6", "7", "8", "9", "10",
                   "11", "12", "13", "14")


def seed_simulated_run(
    db: Database, serial: str = "SN-0001", *, seed: int = 1, operator: str = "olga",
    sample_rate_hz: float = 100.0, window_s: float = 2.0,
) -> int:
    """One finished run of a simulated tactical unit; returns the run id."""
    cfg = ScenarioConfig(grade="tactical", seed=seed, sample_rate_hz=sample_rate_hz,
                         window_s=window_s, settle_s=0.5, rate_dps=90.0, accel_dps2=360.0,
                         serial=serial)
    return store_simulated_run(db, cfg, operator=operator, model="TAC-100",
                               station_name="bench-1", software_version="test",
                               config_hash="0" * 64)


def _errors(rng: random.Random) -> tuple[dict[str, float], dict[str, float]]:
    errors = {n: rng.gauss(0.0, 2e-4) for n in PARAM_NAMES}
    sigma = {n: abs(rng.gauss(1e-6, 2e-7)) for n in PARAM_NAMES}
    return errors, sigma


def _noise(rng: random.Random) -> dict[str, Any]:
    """Noise figures of a navigation-grade unit (migration 0008's row), a little apart."""
    def xyz(mean: float) -> dict[str, float]:
        return {a: mean * rng.uniform(0.8, 1.2) for a in "xyz"}

    return {"arw_deg_rt_h": xyz(0.002), "vrw_mps_rt_h": xyz(0.0025),
            "gyro_bias_instability_deg_h": xyz(0.25), "accel_bias_instability_ug": xyz(9.0),
            "gyro_bias_instability_is_bound": True, "accel_bias_instability_is_bound": True,
            "max_cluster_s": 1.0}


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
                errors, sigma = _errors(rng)
                if rng.random() < 0.1:
                    errors["kxx"] = 6e-3  # beyond the default 5000 ppm: FAIL
                result: dict[str, Any] = {"errors": errors, "sigma": sigma, "iterations": 3,
                                          "residual_rms_mps2": 1e-6, "sequences": []}
                table = judge(profile, SimpleNamespace(**result))
                outcome = "PASS" if table.passed else "FAIL"
                run_id = conn.execute(
                    "INSERT INTO runs (unit_id, operator, profile_name, profile_version, profile,"
                    " site, sample_rate_hz, status, outcome, reasons, started_at, ended_at,"
                    " duration_s, software_version, config_hash, limits_version_id, result)"
                    " VALUES (?, 'olga', ?, ?, ?, ?, 1000, 'finished', ?, ?, ?, ?, 900, 'bench',"
                    " ?, ?, ?)",
                    (unit_id, profile.name, profile.version, body,
                     json.dumps({"latitude_deg": 45.0}), outcome,
                     json.dumps(table.reasons), started,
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
                    "INSERT INTO noise_figures (run_id, unit_id, figures) VALUES (?, ?, ?)",
                    (run_id, unit_id, json.dumps(_noise(rng))))
                conn.execute(
                    'INSERT INTO coefficient_sets (unit_id, run_id, kind, "values", errors,'
                    " sigma, verdicts, passed, created_at)"
                    " VALUES (?, ?, 'solved', '{}', ?, ?, ?, ?, ?)",
                    (unit_id, run_id, json.dumps(errors), json.dumps(sigma),
                     json.dumps(table.as_dict()), int(bool(table.passed)), started))
        done += batch
