"""Runs stored the way the runner stores them, for the page, API and MES tests.

`store_simulated_run` simulates a unit (station.sim.physics) and writes what the runner
writes, through the same store functions: the run row, each sequence attempt with the
runner's spec, windows, measurements and quality, raw chunks of about one second on one
sample clock, events, and at the end the runner's own finishing (station.runner.finish:
the stored raw data read back by the one reader, processed with the profile's settings,
judged by station.verdict, coefficient set + verdict table + outcome + outbox in one
transaction). `store_light_run` writes a finished run without raw data (for listings
and push tests), still in production's shape: its verdicts come from the same judge;
`store_judged_run` one with a chosen kxx, sigma and start time (trends).
"""

from __future__ import annotations

import asyncio
import json
import sqlite3
from dataclasses import replace
from types import SimpleNamespace
from typing import Any

import numpy as np

from station.config import Profile, load_profile
from station.imu.codec import SampleBatch
from station.imu.packets import decode_packets
from station.imu.settings import ImuSettings
from station.mes.records import run_record
from station.runner.checks import stillness
from station.runner.context import RunContext, processing_options
from station.runner.finish import Finisher
from station.runner.jsonable import jsonable
from station.runner.storage import RunStore
from station.sim.physics.scenario import ScenarioConfig, simulate_run
from station.srt.compensation import CoefficientSet
from station.srt.earth import Site
from station.srt.params import PARAM_NAMES
from station.srt.pipeline import SequenceData, measure_sequence
from station.states import Outcome, Phase, SequenceStatus
from station.store import Database
from station.store import events as store_events
from station.store import outbox as store_outbox
from station.store import raw as store_raw
from station.store import runs as store_runs
from station.verdict import judge

SITE = Site(45.0, 100.0, 30.0)


def new_run(serial: str, *, profile: Profile | None = None, site: Site = SITE,
            sample_rate_hz: float = 200.0, operator: str = "alice", model: str = "SIM-IMU",
            station_name: str = "station-1", software_version: str = "0.1.0",
            config_hash: str = "cfg-test", sim_truth: dict | None = None) -> store_runs.NewRun:
    profile = profile or load_profile()
    return store_runs.NewRun(
        serial=serial, model=model, station_name=station_name, site=site,
        operator=operator, profile_name=profile.name, profile_version=profile.version,
        profile=profile.as_dict(), profile_sha256=profile.sha256(),
        sample_rate_hz=sample_rate_hz, software_version=software_version,
        config_hash=config_hash, sim_truth=sim_truth,
        coefficients_in=jsonable(CoefficientSet.nominal().as_dict()))


def imu_packets(imu: ImuSettings, dtheta: np.ndarray, dv: np.ndarray, first_index: int
                ) -> tuple[bytes, dict[str, np.ndarray]]:
    """The packets an IMU with settings `imu` sends for these increments (the simulated
    device's encoding), and the arrays the reader makes of them (t, dtheta, dv, counter,
    status), for sample indices from `first_index`."""
    gyro, accel = imu.from_increments(dtheta, dv)
    codec = imu.make_codec()
    n = len(dtheta)
    packets = codec.encode_batch(SampleBatch(
        counter=(first_index + np.arange(n)) * imu.counter_step % codec.counter_modulus,
        status=np.full(n, codec.all_ok_status), gyro=gyro, accel=accel,
        temperature=np.full(n, 25.0)))
    arrays = dict(zip(("t", "dtheta", "dv", "counter", "status"),
                      decode_packets(imu, packets, first_index), strict=True))
    return packets, arrays


def add_first_format_chunk(conn: sqlite3.Connection, *, run_id: int, seq_key: str,
                           attempt: int, first_sample_index: int, arrays: dict[str, np.ndarray],
                           packets: bytes | None, phase: str = "calibration") -> None:
    """A raw chunk as the station's first format stored it (before migration 0009): the
    decoded arrays as float64 .npz beside the packets as received."""
    conn.execute(
        "INSERT INTO raw_chunks (run_id, phase, seq_key, attempt, first_sample_index, n, "
        "codec, arrays, packets) VALUES (?, ?, ?, ?, ?, ?, 'npz', ?, ?)",
        (run_id, phase, seq_key, attempt, first_sample_index, len(arrays["t"]),
         store_raw.encode_arrays(*(arrays[k] for k in ("t", "dtheta", "dv", "counter",
                                                        "status"))), packets))


def store_simulated_run(db: Database, cfg: ScenarioConfig, *, profile: Profile | None = None,
                        imu: ImuSettings | None = None, first_format: bool = False,
                        **run: Any) -> int:
    """Simulate `cfg` and store the run as the runner would; returns the run id.

    With `imu` (settings at the scenario's rate) the chunks hold the packets that IMU
    sends and the arrays the reader decodes from them, as a station stores them; without,
    the simulated arrays only. `first_format`: chunks as the first format stored them
    (`add_first_format_chunk`), for the conversion of existing databases."""
    profile = profile or load_profile()
    rec, truth = simulate_run(cfg)
    rate = float(cfg.sample_rate_hz)
    new = new_run(cfg.serial, profile=profile, site=cfg.site, sample_rate_hz=rate,
                  sim_truth=json.loads(json.dumps(truth, default=float)), **run)
    with db.write() as conn:
        run_id = store_runs.create_run(conn, new)
    options = processing_options(profile)
    chunk = max(1, round(rate))  # about one second per chunk, as the runner writes them
    first_index = 0
    for pos, s in enumerate(rec.sequences):
        spec = {**s.spec.as_dict(), "rate_dps": s.rate_dps, "shared_start_window": False}
        with db.write() as conn:
            rid = store_runs.start_sequence(conn, run_id, phase=Phase.CALIBRATION,
                                            seq_key=s.key, seq_id=s.spec.id, position=pos,
                                            attempt=1, spec=spec)
        if imu is not None:  # on the simulation's own sample clock, as the IMU's
            clock0 = round(float(s.t[0]) * rate) - 1
            packets, arrays = imu_packets(imu, s.dtheta, s.dv, clock0)
            s = replace(s, t=arrays["t"], dtheta=arrays["dtheta"], dv=arrays["dv"])
        for i in range(0, len(s.t), chunk):
            sl = slice(i, i + chunk)
            n = len(s.t[sl])
            with db.write() as conn:
                if imu is None:
                    store_raw.add_chunk(
                        conn, run_id=run_id, phase=Phase.CALIBRATION, seq_key=s.key,
                        attempt=1, first_sample_index=first_index + i, t=s.t[sl],
                        dtheta=s.dtheta[sl], dv=s.dv[sl],
                        counter=np.arange(first_index + i, first_index + i + n) % 128,
                        status=np.full(n, 0x77))
                    continue
                size = imu.make_codec().packet_size
                part = {k: v[sl] for k, v in arrays.items()}
                raw = packets[i * size:(i + n) * size]
                if first_format:
                    add_first_format_chunk(conn, run_id=run_id, seq_key=s.key, attempt=1,
                                           first_sample_index=clock0 + i, arrays=part,
                                           packets=raw)
                else:
                    store_raw.add_chunk(conn, run_id=run_id, phase=Phase.CALIBRATION,
                                        seq_key=s.key, attempt=1,
                                        first_sample_index=clock0 + i, packets=raw,
                                        imu=imu, **part)
        first_index += len(s.t)
        data = SequenceData(s.key, s.spec, s.t, s.dtheta, s.dv, s.start_window_s,
                            s.end_window_s, s.rate_dps)
        m = measure_sequence(data, cfg.site, options)
        quality: dict[str, Any] = {}
        for name, (a, b) in (("start_window", s.start_window_s),
                             ("end_window", s.end_window_s)):
            sl = (s.t > a) & (s.t <= b)
            quality[name] = stillness(s.t[sl], s.dtheta[sl], s.dv[sl],
                                      max_rate_dps=profile.still_gyro_dps,
                                      max_accel_std_mps2=profile.still_accel_mps2).as_dict()
        quality["samples"] = len(s.t)
        quality["measure"] = jsonable(getattr(m, "quality", {}) or {})
        with db.write() as conn:
            store_runs.end_sequence(conn, rid, status=SequenceStatus.OK,
                                    windows=(*s.start_window_s, *s.end_window_s),
                                    measurements=jsonable(m.as_dict()), quality=quality)
            store_runs.update_duration(conn, run_id, first_index / rate)
            store_events.add_event(conn, run_id=run_id, kind="sequence",
                                   message=f"sequence {s.spec.id} ({s.key}) done, attempt 1",
                                   sample_index=first_index,
                                   data={"key": s.key, "attempt": 1, "phase": "calibration"})
    ctx = RunContext(run_id, cfg.serial, new.operator, profile, cfg.site, rate, resumed=False)

    async def finish() -> None:
        f = Finisher(ctx, RunStore(db), lambda: first_index / rate)
        result = await f.solve()
        f.keep(result)
        await f.store_result(result, judge(profile, result))

    asyncio.run(finish())
    return run_id


def store_light_run(db: Database, serial: str, outcome: str = "PASS", *,
                    outbox: bool = False, coefficients: bool = True) -> int:
    """A finished run without raw data. PASS/FAIL: a solved set judged by station.verdict
    (FAIL: kxx beyond its limit); `coefficients=False`: a FAIL without a result, as when a
    sequence failed every attempt; ABORTED: stopped by the operator."""
    profile = load_profile()
    with db.write() as conn:
        run_id = store_runs.create_run(conn, new_run(serial, profile=profile))
        if outcome == Outcome.ABORTED:
            store_runs.finish_run(conn, run_id, outcome=Outcome.ABORTED,
                                  reasons=["aborted by the operator"], duration_s=1.0,
                                  aborted_by="alice")
            return run_id
        if not coefficients:
            store_runs.finish_run(
                conn, run_id, outcome=Outcome.FAIL, duration_s=1.0,
                reasons=["sequence 1 (s0) failed 3 times; last: the unit did not come to "
                         "rest before the start window within 30 s"])
        else:
            errors = dict.fromkeys(PARAM_NAMES, 1e-5)
            if outcome == Outcome.FAIL:
                errors["kxx"] = 6e-3
            result = SimpleNamespace(errors=errors, sigma=dict.fromkeys(PARAM_NAMES, 1e-7),
                                     residual_rms_mps2=1e-6)
            table = judge(profile, result)
            store_runs.add_coefficient_set(
                conn, unit_id=store_runs.unit_id(conn, serial), run_id=run_id, kind="solved",
                values=jsonable(CoefficientSet.nominal().as_dict()), errors=errors,
                sigma=result.sigma, verdicts=table)
            store_runs.finish_run(
                conn, run_id, outcome=Outcome.PASS if table.passed else Outcome.FAIL,
                reasons=table.reasons, duration_s=1.0,
                result={"errors": errors, "sigma": result.sigma, "iterations": 3,
                        "residual_rms_mps2": 1e-6, "sequences": []})
        if outbox:
            store_outbox.enqueue(conn, run_id, run_record(conn, run_id))
    return run_id


def store_judged_run(db: Database, serial: str, kxx: float, sigma: float, *,
                     started_at: str, profile: Profile | None = None) -> int:
    """A finished run whose solved set was judged by station.verdict under `profile`."""
    profile = profile or load_profile()
    errors = dict.fromkeys(PARAM_NAMES, 1e-6) | {"kxx": kxx}
    sigmas = dict.fromkeys(PARAM_NAMES, 1e-7) | {"kxx": sigma}
    table = judge(profile, SimpleNamespace(errors=errors, sigma=sigmas,
                                           residual_rms_mps2=1e-6))
    with db.write() as conn:
        run_id = store_runs.create_run(conn, new_run(serial, profile=profile))
        conn.execute("UPDATE runs SET started_at = ? WHERE id = ?", (started_at, run_id))
        store_runs.add_coefficient_set(conn, unit_id=store_runs.unit_id(conn, serial),
                                       run_id=run_id, kind="solved", values={},
                                       errors=errors, sigma=sigmas, verdicts=table)
        store_runs.finish_run(conn, run_id, duration_s=1.0, reasons=table.reasons,
                              outcome=Outcome.PASS if table.passed else Outcome.FAIL)
    return run_id
