"""`StationService`: the station as the web app and the CLI see it. One run at a time.

A run is a fixture run: the units in the fixture's slots (one IMU stream per slot; a
one-slot station is given one), turned by one motion program, each with its own run
(station.runner.run). `start_run(serial)` puts a unit in slot 1; `start_fixture_run`
takes one serial per slot (None for an empty slot).

    service = StationService(db, fixture, imu, station_name="bench-1", site=site,
                             profile=load_profile())
    await service.start()                       # connects fixture and IMU, finds
                                                # interrupted runs (marks 'running' ones)
    run_id = await service.start_run("SN-1", operator="alice")
    async for event in service.subscribe():     # live events (runner.events.Event)
        ...
    outcome = await service.wait(run_id)        # RunOutcome, once the run has ended
    await service.stop()                        # a run still going is left 'interrupted'

All methods are called from the event loop that called `start()`. None blocks for long:
`start_run`, `abort` and `resume` return once the request is recorded (the run goes on
in a task); their database writes go to the writer thread, so the loop never waits for
SQLite (station.store.writer).

`snapshot()` is a plain JSON-able dict for the operator panel::

    {"station": str, "busy": bool, "run_id": int | None, "serial": str | None,
     "state": "idle" | "starting" | "homing" | "sequences" | "processing" |
              "verification" | "finished" | "aborted",
     "step": str,                                 # current step, for people
     "tiles": [{"key": "s0", "id": "1", "position": 0, "attempt": 1, "reused": bool,
                "state": "pending" | "moving" | "settling" | "averaging" | "rotating" |
                         "done" | "repeated" | "failed"}],
     "time_left_s": float, "duration_s": float,   # station (IMU clock) seconds
     "fixture": {"inner": deg, "outer": deg},
     "imu": {"rate_hz", "connected", "missing", "crc_errors", "last_error"},
     "outcome": "PASS" | "FAIL" | "ABORTED" | None, "reasons": [str],
     "needs_approval": [str],                     # a FAIL an engineer may approve: why
     "instructions": [str],                       # what the operator must do now
     "warnings": [str],                           # conditions going on (locked database)
     "schedule": {"duration_s", "naive_duration_s", "shared_windows"} | None,
     "interrupted_runs": [run ids],
     "slots": int,                                # the fixture's slots
     "fixture_run_id": int | None,
     "units": [{"slot", "run_id", "serial", "state", "tiles", "imu", "outcome",
                "reasons", "duration_s"}]}         # one per occupied slot
The top-level run fields are those of the unit in the lowest occupied slot.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Sequence
from typing import Any

from station.config import Profile
from station.fixture.interface import Fixture
from station.imu.stream import ImuStream
from station.runner.events import Event, EventBus
from station.runner.run import RAW_BUFFER_S, CalibrationRun, RunOutcome, RunRequest
from station.runner.schedule import Timing, naive_duration
from station.srt.earth import Site
from station.states import RunState
from station.store import disk
from station.store import runs as runs_store
from station.store.db import Database

log = logging.getLogger(__name__)

#: How often the panel's free space and days left are measured again, s.
USAGE_EVERY_S = 30.0


class StationBusy(Exception):
    """A run is already going on this station."""


class StationService:
    def __init__(
        self, db: Database, fixture: Fixture, imu: ImuStream | Sequence[ImuStream], *,
        station_name: str, site: Site, profile: Profile,
        station_config: dict[str, Any] | None = None,
        sim_truth: dict[str, Any] | Sequence[dict[str, Any]] | None = None,
        model: str | None = None,
        fixture_timeout_s: float = 120.0,
        raw_buffer_s: float = RAW_BUFFER_S,
        on_stop: Callable[[], Awaitable[None]] | None = None,
    ) -> None:
        self.db = db
        self.fixture = fixture
        #: One IMU stream per slot of the fixture (slot 1 first).
        self.imus: list[ImuStream] = list(imu) if isinstance(imu, list | tuple) else [imu]
        if not self.imus:
            raise ValueError("a station needs at least one slot (one IMU stream)")
        self.imu = self.imus[0]
        self.station_name = station_name
        self.site = site
        self.profile = profile
        self.station_config = station_config
        #: The simulated units' truths by slot (simulators only).
        self.sim_truths: tuple[dict[str, Any] | None, ...] | None = (
            None if sim_truth is None else (sim_truth,) if isinstance(sim_truth, dict)
            else tuple(sim_truth))
        self.model = model
        self.fixture_timeout_s = fixture_timeout_s
        #: IMU data (s) that may wait in memory for the database ([storage] raw_buffer_s).
        self.raw_buffer_s = raw_buffer_s
        self.bus = EventBus()
        self.current: CalibrationRun | None = None
        self._task: asyncio.Task | None = None
        self._on_stop = on_stop
        self._started = False
        self._launching = False
        self._usage: tuple[float, disk.Usage] | None = None
        #: Set by the simulator factory: the simulated devices, for demos and tests.
        self.sim: Any = None

    # -- life cycle ---------------------------------------------------------------------

    async def start(self) -> None:
        """Mark runs left 'running' by a crash as interrupted; connect IMU and fixture."""
        found = await self.db.run_write(runs_store.mark_running_as_interrupted)
        for rid in found:
            self.bus.publish(Event("state", f"run {rid} was interrupted (station stopped or "
                                   "crashed): it can be resumed", rid, "warning"))
        for imu in self.imus:
            await imu.start()
        await self.fixture.connect()
        self._started = True

    async def stop(self) -> None:
        """Stop the station; a run still going stays 'interrupted' (resumable)."""
        if self._task is not None and not self._task.done():
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._task
        # Each step is bounded: a link that does not answer must not keep the station from
        # stopping (everything measured is already committed to the database).
        with contextlib.suppress(Exception):
            await asyncio.wait_for(self.fixture.stop(), 5.0)
        with contextlib.suppress(Exception):
            await asyncio.wait_for(self.fixture.close(), 5.0)
        for imu in self.imus:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(imu.stop(), 5.0)
        self.bus.close()
        if self._on_stop is not None:
            try:
                await asyncio.wait_for(self._on_stop(), 15.0)
            except TimeoutError:
                log.warning("the simulated devices did not stop within 15 s")
        self._started = False

    async def __aenter__(self) -> StationService:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    # -- runs ---------------------------------------------------------------------------

    @property
    def busy(self) -> bool:
        return self._task is not None and not self._task.done()

    async def _launch(self, run: CalibrationRun) -> int:
        if not self._started:
            raise RuntimeError("StationService.start() has not been called")
        if self.busy or self._launching:
            raise StationBusy(
                f"run {self.current.run_id if self.current else '?'} is in progress on this "
                "station: wait for it to end or abort it"
            )
        self._launching = True  # the run row is being written: no second start meanwhile
        try:
            run_id = await run.prepare()
        finally:
            self._launching = False
        self.current = run
        self._task = asyncio.create_task(run.execute(), name=f"run {run_id}")
        self._task.add_done_callback(self._ended)
        return run_id

    def _ended(self, task: asyncio.Task) -> None:
        # The run's task is over only after its last writes (the outcome event is
        # published before them): tell watchers the station is free, so the panel's
        # last frame shows the result and not a busy station.
        run_id = self.current.run_id if self.current is not None else None
        self.bus.publish(Event("state", "the station is ready for the next unit", run_id,
                               data={"state": RunState.IDLE}))

    @property
    def slots(self) -> int:
        return len(self.imus)

    async def start_run(self, serial: str, operator: str, profile: Profile | None = None) -> int:
        """Start calibrating unit `serial` in slot 1; returns the new run id at once."""
        serial = serial.strip()
        if not serial:
            raise ValueError("serial number is empty: scan or type the unit's serial number")
        return await self.start_fixture_run([serial] + [None] * (self.slots - 1), operator,
                                            profile)

    async def start_fixture_run(self, serials: Sequence[str | None], operator: str,
                                profile: Profile | None = None) -> int:
        """Start one fixture run with the unit `serials[i]` in slot i + 1 (None or "" for
        an empty slot); returns the run id of the lowest occupied slot at once."""
        cleaned = tuple((s or "").strip() or None for s in serials)
        if len(cleaned) != self.slots:
            raise ValueError(f"{len(cleaned)} serial numbers for the fixture's {self.slots} "
                             "slots: give one per slot (empty for an empty slot)")
        if not any(cleaned):
            raise ValueError("no serial number: scan or type the serial number of the unit "
                             "in each occupied slot")
        dup = {s for s in cleaned if s and cleaned.count(s) > 1}
        if dup:
            raise ValueError(f"serial number {sorted(dup)[0]} is scanned for two slots: each "
                             "unit sits in one slot")
        self._check_room(profile or self.profile, sum(1 for s in cleaned if s))
        req = RunRequest(serials=cleaned, operator=operator, station_name=self.station_name,
                         site=self.site, profile=profile or self.profile, model=self.model,
                         sim_truths=self.sim_truths, station_config=self.station_config)
        run = CalibrationRun(self.db, self.fixture, self.imus, self.bus, request=req,
                             fixture_timeout_s=self.fixture_timeout_s,
                             raw_buffer_s=self.raw_buffer_s)
        return await self._launch(run)

    def _check_room(self, profile: Profile, units: int) -> None:
        """Refuse a run whose raw data would not fit on the database's disk (DiskTooSmall,
        naming the folder and the figures): its IMU time in the profile's order (twice with
        the verification pass) at the fastest slot's rate."""
        # The naive order's time: an upper bound of the schedule's, without its search.
        one_pass = naive_duration(list(profile.sequences), Timing.from_profile(profile),
                                  (0.0, 0.0))
        imu_s = one_pass * (2 if profile.verification else 1)
        rate = max(float(imu.sample_rate_hz) for imu in self.imus)
        disk.check_room(self.db.path, disk.expected_run_bytes(imu_s, rate, units))

    async def resume(self, run_id: int, by: str) -> int:
        """Resume an interrupted run: re-home, then the sequences not yet complete."""
        run = CalibrationRun(self.db, self.fixture, self.imus, self.bus, resume_run_id=run_id,
                             resumed_by=by, fixture_timeout_s=self.fixture_timeout_s,
                             raw_buffer_s=self.raw_buffer_s)
        return await self._launch(run)

    async def abort(self, run_id: int, by: str, reason: str) -> None:
        """Abort the current run: both axes stopped, run ABORTED by `by` with `reason`."""
        run = self.current
        if run is None or run_id not in run.run_ids or not self.busy:
            raise ValueError(f"run {run_id} is not in progress on this station")
        run.request_abort(by, reason or "aborted by the operator")
        assert self._task is not None
        self._task.cancel()

    async def wait(self, run_id: int | None = None) -> RunOutcome:
        """The outcome of the current (or given) run once its fixture run has ended."""
        run = self.current
        if run is None or (run_id is not None and run_id not in run.run_ids):
            raise ValueError(f"run {run_id} is not the station's current run")
        await run.done.wait()
        assert run.final is not None
        if run_id is None:
            return run.final
        return next(o for o in run.finals if o.run_id == run_id)

    async def wait_all(self) -> list[RunOutcome]:
        """Every unit's outcome of the current fixture run (by slot), once it has ended."""
        run = self.current
        if run is None:
            raise ValueError("no run has been started on this station")
        await run.done.wait()
        return run.finals

    def interrupted_runs(self) -> list[dict[str, Any]]:
        """Interrupted runs (newest first): id, serial, operator, started_at, ..."""
        return runs_store.interrupted_runs(self.db)

    # -- observation --------------------------------------------------------------------

    def snapshot(self) -> dict[str, Any]:
        usage = self.disk_usage()
        base: dict[str, Any] = {"station": self.station_name, "busy": self.busy,
                                "interrupted_runs": [r["id"] for r in self.interrupted_runs()],
                                "slots": self.slots,
                                "disk": usage.as_dict() if usage is not None else None}
        run = self.current
        if run is None:
            stats = self.imu.stats.as_dict()
            base.update({"run_id": None, "serial": None, "state": RunState.IDLE,
                         "step": "ready: scan a serial number to start", "tiles": [],
                         "time_left_s": 0.0, "duration_s": 0.0,
                         "fixture": {"inner": None, "outer": None},
                         "imu": {k: stats.get(k) for k in
                                 ("rate_hz", "connected", "missing", "crc_errors",
                                  "last_error")},
                         "outcome": None, "reasons": [], "needs_approval": [],
                         "instructions": [], "warnings": [],
                         "schedule": None, "fixture_run_id": None, "units": []})
            return base
        base.update(run.snapshot())
        return base

    def disk_usage(self) -> disk.Usage | None:
        """The database's disk: free space and days left at the current rate (measured at
        most every `USAGE_EVERY_S`); None when it cannot be measured (logged)."""
        now = time.monotonic()
        if self._usage is None or now - self._usage[0] >= USAGE_EVERY_S:
            try:
                self._usage = (now, disk.usage(self.db))
            except Exception:
                log.exception("could not measure the free space of %s", self.db.path)
                return None
        return self._usage[1]

    async def subscribe(self) -> AsyncIterator[Event]:
        """Live events from now on (state, sequence, progress, fixture, imu, fault,
        outcome, instruction); ends when the station stops."""
        async for e in self.bus.subscribe():
            yield e
