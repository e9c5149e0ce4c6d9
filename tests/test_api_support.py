"""Helpers of the API and MES tests: stored runs and a real uvicorn server on loopback.

`store_calibrated_run` stores a simulated unit's run the way the runner does (sequence
attempts with windows, raw chunks of about one second, the processing result, the solved
coefficient set, the finished run with its outbox row), through the store's own functions.
"""

from __future__ import annotations

import contextlib
import json
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import uvicorn
from fastapi import FastAPI

from app.api import build_api_router
from station.config import load_profile
from station.sim.physics.scenario import ScenarioConfig, simulate_run
from station.srt.earth import Site
from station.srt.pipeline import SequenceData, process
from station.store import Database
from station.store import raw as raw_store
from station.store import runs as run_store

SITE = Site(45.0, 100.0, 30.0)


def _new_run(serial: str, sample_rate_hz: float, site: Site) -> run_store.NewRun:
    profile = load_profile()
    return run_store.NewRun(
        serial=serial,
        model="SIM-IMU",
        station_name="station-1",
        site={"latitude_deg": site.latitude_deg, "height_m": site.height_m,
              "fixture_heading_deg": site.fixture_heading_deg},
        operator="alice",
        profile_name=profile.name,
        profile_version=profile.version,
        profile=profile.as_dict(),
        profile_sha256=profile.sha256(),
        sample_rate_hz=sample_rate_hz,
        software_version="0.1.0",
        config_hash="cfg-test",
    )


def outbox_insert(conn: Any, run_id: int, payload: dict[str, Any]) -> None:
    conn.execute(
        "INSERT INTO outbox (run_id, payload, idempotency_key) VALUES (?, ?, ?)",
        (run_id, json.dumps(payload), f"run-{run_id}-result"),
    )


def store_calibrated_run(db: Database, serial: str = "SIM-0001", seed: int = 1) -> int:
    """Simulate, store and process one unit's SRT run; returns its run id."""
    cfg = ScenarioConfig(
        grade="navigation", seed=seed, serial=serial, sample_rate_hz=200.0, window_s=4.0,
        settle_s=1.0, site=SITE,
    )
    rec, truth = simulate_run(cfg)
    with db.write() as conn:
        run_id = run_store.create_run(conn, _new_run(serial, cfg.sample_rate_hz, SITE))
    for pos, s in enumerate(rec.sequences):
        spec = {**s.spec.as_dict(), "rate_dps": s.rate_dps}
        with db.write() as conn:
            rid = run_store.start_sequence(
                conn, run_id, phase="calibration", seq_key=s.key, seq_id=s.spec.id,
                position=pos, attempt=1, spec=spec,
            )
        step = int(cfg.sample_rate_hz)  # about one second per chunk, as the runner stores
        for i in range(0, len(s.t), step):
            sl = slice(i, i + step)
            n = len(s.t[sl])
            with db.write() as conn:
                raw_store.add_chunk(
                    conn, run_id=run_id, phase="calibration", seq_key=s.key, attempt=1,
                    first_sample_index=i, t=s.t[sl], dtheta=s.dtheta[sl], dv=s.dv[sl],
                    counter=np.arange(i, i + n) % 128, status=np.full(n, 0x77),
                )
        with db.write() as conn:
            run_store.end_sequence(
                conn, rid, status="ok",
                windows=(*s.start_window_s, *s.end_window_s),
                measurements={"note": "stored by the test"}, quality={"still": True},
            )
    data = [
        SequenceData(s.key, s.spec, s.t, s.dtheta, s.dv, s.start_window_s, s.end_window_s,
                     s.rate_dps)
        for s in rec.sequences
    ]
    result = process(data, SITE)
    unit_id = int(db.query_one("SELECT id FROM units WHERE serial = ?", (serial,))["id"])
    with db.write() as conn:
        run_store.add_coefficient_set(
            conn, unit_id=unit_id, run_id=run_id, kind="solved",
            values=result.coefficients.as_dict(), errors=result.errors,
            sigma={k: v for k, v in result.sigma.items() if v is not None}, passed=True,
        )
        run_store.finish_run(
            conn, run_id, outcome="PASS", reasons=["all parameters within limits"],
            duration_s=float(rec.sequences[-1].t[-1]), result=result.as_dict(),
        )
        conn.execute("UPDATE runs SET sim_truth = ? WHERE id = ?", (json.dumps(truth), run_id))
        outbox_insert(conn, run_id, {"run_id": run_id, "serial": serial, "outcome": "PASS"})
    return run_id


def calibrate_sim_run(db: Database, serial: str = "SIM-REAL-1", seed: int = 3) -> int:
    """One real calibration by the station's runner on the simulated fixture and IMU
    (Modbus on loopback, KVH packets on a pty), short windows to keep it near 15 s."""
    import asyncio

    from station.config import profile_with
    from station.runner.sim import build_sim_station

    async def run() -> int:
        profile = profile_with(
            load_profile(), **{"windows.length_s": 2.0, "profile.name": "api-test-short"}
        )
        station = await build_sim_station(
            db, profile, grade="navigation", seed=seed, speed=40.0, sample_rate_hz=200.0
        )
        await station.start()
        try:
            run_id = await station.start_run(serial, "alice")
            outcome = await station.wait(run_id)
        finally:
            await station.stop()
        if outcome.outcome != "PASS":
            raise RuntimeError(f"simulated calibration did not pass: {outcome.reasons}")
        return run_id

    return asyncio.run(run())


def store_light_run(
    db: Database, serial: str, outcome: str = "PASS", *, outbox: bool = False
) -> int:
    """A finished run without raw data (for listings and push tests)."""
    with db.write() as conn:
        run_id = run_store.create_run(conn, _new_run(serial, 200.0, SITE))
        run_store.finish_run(
            conn, run_id, outcome=outcome, reasons=[f"stored by the test as {outcome}"],
            duration_s=1.0,
        )
        if outbox:
            outbox_insert(conn, run_id, {"run_id": run_id, "serial": serial, "outcome": outcome})
    return run_id


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ServerThread:
    """A real uvicorn server on 127.0.0.1 in a background thread."""

    def __init__(self, app: Any, port: int | None = None) -> None:
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        config = uvicorn.Config(
            app, host="127.0.0.1", port=self.port, log_level="warning", lifespan="off"
        )
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def start(self) -> ServerThread:
        self.thread.start()
        deadline = time.monotonic() + 10
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError(f"server on port {self.port} did not start")
            time.sleep(0.01)
        return self

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(10)


@contextlib.contextmanager
def api_server(db: Database) -> Iterator[ServerThread]:
    app = FastAPI(title="SRT station API (test)")
    app.include_router(build_api_router(db), prefix="/api/v1")
    server = ServerThread(app).start()
    try:
        yield server
    finally:
        server.stop()
