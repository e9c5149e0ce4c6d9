"""A live web station for browser tests and the page benchmark: uvicorn on a loopback
ephemeral port, in a thread with its own event loop, over a simulated fixture and IMU."""

from __future__ import annotations

import asyncio
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from app.server import bound_port, serve_station
from app.settings import AppSettings
from station.config import Profile, load_profile, profile_with
from station.runner.service import StationService
from station.runner.sim import build_sim_station
from station.store import Database


def short_profile() -> Profile:
    """All 17 sequences with 1 s windows and fast moves: about 17 s at speed x10.

    These tests check the web station, not calibration accuracy, so the sigma and
    residual limits are wide: 1 s windows leave about 3x the noise of the production
    profile's 10 s, and the residual of such a fast simulated run varies from run to run
    (0.1 to 0.4 mm/s^2 seen) around the production limit of 0.2 mm/s^2. The |value| limits
    are those of production."""
    changes: dict[str, Any] = {
        "windows.length_s": 1.0, "motion.settle_s": 0.2, "motion.rate_dps": 90.0,
        "motion.acc_dps2": 360.0, "motion.travel_rate_dps": 180.0,
        "motion.travel_acc_dps2": 720.0, "stillness.window_s": 0.2,
        "limits.residual_rms_max_mps2": 2e-3,
    }
    for g in ("gyro_scale", "gyro_asym", "gyro_orth", "accel_scale", "accel_asym",
              "accel_mis", "accel_bias"):
        changes[f"limits.groups.{g}.max_sigma"] = 1000
    return profile_with(load_profile(), **changes)


@dataclass
class LiveStation:
    url: str
    db: Database
    station: StationService
    loop: asyncio.AbstractEventLoop
    _stop: asyncio.Event
    _thread: threading.Thread
    errors: list[BaseException] = field(default_factory=list)

    def call(self, coro: Any, timeout: float = 30.0) -> Any:
        """Run a coroutine on the station's loop from the test thread."""
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def close(self) -> None:
        self.loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(30)


#: The live stations' IMU rate: the pages show a run's tiles, results, plots and
#: certificate, none of which needs more samples; a fifth of the CPU of 1 kHz.
SAMPLE_RATE_HZ = 200.0


def start_live_station(db: Database, db_path: Path, *, speed: float = 10.0,
                       sample_rate_hz: float = SAMPLE_RATE_HZ, slots: int = 1) -> LiveStation:
    ready = threading.Event()
    box: dict[str, Any] = {}
    errors: list[BaseException] = []

    def on_ready(server: Any, station: Any) -> None:
        box["port"] = bound_port(server)
        box["station"] = station
        ready.set()

    def main() -> None:
        loop = asyncio.new_event_loop()
        asyncio.set_event_loop(loop)
        stop = asyncio.Event()
        box["loop"], box["stop"] = loop, stop

        async def make() -> StationService:
            return await build_sim_station(db, short_profile(), grade="navigation", seed=5,
                                           speed=speed, sample_rate_hz=sample_rate_hz,
                                           slots=slots)
        try:
            loop.run_until_complete(serve_station(
                AppSettings(db_path=db_path, station_name="browser-test"), db, make,
                port=0, on_ready=on_ready, should_exit=stop))
        except BaseException as e:  # reported by the test, not lost in the thread
            errors.append(e)
            ready.set()
        finally:
            loop.close()

    thread = threading.Thread(target=main, name="live-station", daemon=True)
    thread.start()
    if not ready.wait(60) or errors:
        raise RuntimeError(f"the live station did not start: {errors}")
    return LiveStation(url=f"http://127.0.0.1:{box['port']}", db=db, station=box["station"],
                       loop=box["loop"], _stop=box["stop"], _thread=thread, errors=errors)
