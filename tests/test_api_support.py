"""Helpers of the API and MES tests: stored runs and a real uvicorn server on loopback.

`store_calibrated_run` and `store_light_run` (tests/stored_runs.py) store runs in the
shape the runner writes them; `calibrate_sim_run` has the runner itself do one.
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import uvicorn
from fastapi import FastAPI

from app.api import station_api_router
from station.config import load_profile
from station.sim.physics.scenario import ScenarioConfig
from station.store import Database
from tests.stored_runs import SITE, store_light_run, store_simulated_run

__all__ = ["CALIBRATED_SERIAL", "SITE", "ServerThread", "api_server", "calibrate_sim_run",
           "free_port", "store_calibrated_run", "store_light_run"]

#: The unit of the session's one real calibration (tests/conftest.py `calibrated_station`).
CALIBRATED_SERIAL = "SIM-REAL-1"


def store_calibrated_run(db: Database, serial: str = "SIM-0001", seed: int = 1) -> int:
    """Simulate, store and process one navigation-grade unit's run as the runner does."""
    return store_simulated_run(db, ScenarioConfig(
        grade="navigation", seed=seed, serial=serial, sample_rate_hz=200.0, window_s=4.0,
        settle_s=1.0, site=SITE))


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
    app.include_router(station_api_router(db), prefix="/api/v1")
    server = ServerThread(app).start()
    try:
        yield server
    finally:
        server.stop()
