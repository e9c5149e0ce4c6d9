"""One fixture run: the state machine from "start" to PASS/FAIL of every unit on it.

A fixture run carries the units of the fixture's slots (one on a one-slot station),
turned by one motion program; each unit has its own run (station.runner.unit.UnitRun:
its run row, raw data, tiles, coefficients, verdict, outbox and MES record) linked to the
fixture run (migration 0007). States (station.states.RunState): starting -> homing ->
sequences -> processing [-> verification] -> finished, or -> aborted from anywhere. The
modules of the runner:

- context.py  a unit run's frozen context (ids, profile, site, serial, sample rate);
- unit.py     one unit's part: its run row (new, or the interrupted run to resume), its
              recorder, its live view and its ending;
- step.py     the sequences of a pass, each attempt (move once, then per unit: wait
              still, measure, check);
- finish.py   process a unit's stored raw data, store coefficients + verdict table +
              outcome + outbox in one transaction (the judge is station.verdict);
- faults.py   what hardware trouble does (abort, repeat, fail);
- capture.py  the IMU data path (ring of recent samples, captures, raw chunks);
- storage.py  the writes, on the database's writer thread; live.py what watchers see.

What is stored when (nothing is kept only in memory), per unit run:
- the run row at the start (profile, site, software version, config hash, sim truth,
  fixture run and slot), all units' rows and the fixture run in one transaction;
- raw IMU samples in chunks of about one second as they arrive (station.runner.capture);
- each sequence attempt's row when it starts, its measurements when it ends;
- fixture commands, faults and state changes as events with the IMU sample index;
- at the end, in one transaction: coefficient set and verdicts, outcome, outbox row.

The emergency stop, a lost fixture link, a heartbeat fault, a database that stays locked
until the raw-data buffer is full, and the operator's abort end every unit's run as
ABORTED with who or what stopped it; the fixture is stopped. A lost IMU aborts only its
unit's run; the others go on. A crash leaves the runs 'running'; the station marks them
'interrupted' at the next start and `resume` continues the fixture run, after re-homing,
from the first sequence that some unit still lacks (each unit keeps its ok attempts).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Awaitable
from dataclasses import dataclass, replace
from typing import Any, TypeVar

from station.config import Profile
from station.fixture.interface import Fixture
from station.imu.stream import ImuStream
from station.runner.events import EventBus
from station.runner.faults import RunAborted, RunFailed, SequenceFailed, guard
from station.runner.finish import RunOutcome
from station.runner.step import SequencePass
from station.runner.storage import StorageFailed
from station.runner.unit import RAW_BUFFER_S, UnitRun
from station.srt.earth import Site
from station.srt.pipeline import ProcessResult
from station.states import Phase, RunState, TileState
from station.store import runs as runs_store
from station.store.db import Database
from station.verdict import VerdictTable, judge

log = logging.getLogger(__name__)

T = TypeVar("T")

__all__ = ["RAW_BUFFER_S", "CalibrationRun", "RunAborted", "RunOutcome", "RunRequest",
           "SequenceFailed"]


@dataclass(frozen=True)
class RunRequest:
    """A new fixture run: `serials` by slot (slot 1 first; None for an empty slot)."""

    serials: tuple[str | None, ...]
    operator: str
    station_name: str
    site: Site
    profile: Profile
    model: str | None = None
    sim_truths: tuple[dict[str, Any] | None, ...] | None = None  # by slot, simulators only
    station_config: dict[str, Any] | None = None  # body, for the config hash


class CalibrationRun:
    """Executes one fixture run; `await run.execute()` returns the first unit's RunOutcome
    (`run.finals` has every unit's). Never raises for hardware trouble: that becomes an
    ABORTED or FAIL outcome."""

    def __init__(self, db: Database, fixture: Fixture, imus: list[ImuStream], bus: EventBus, *,
                 request: RunRequest | None = None, resume_run_id: int | None = None,
                 resumed_by: str | None = None, fixture_timeout_s: float = 120.0,
                 raw_buffer_s: float = RAW_BUFFER_S) -> None:
        if (request is None) == (resume_run_id is None):
            raise ValueError("give either a new run request or a run id to resume")
        if request is not None:
            if len(request.serials) != len(imus):
                raise ValueError(f"{len(request.serials)} serial numbers for {len(imus)} "
                                 "slots: give one per slot (empty for an empty slot)")
            if not any(request.serials):
                raise ValueError("no unit to calibrate: scan the serial number of at least "
                                 "one unit")
        self.db = db
        self.fixture = fixture
        self.imus = imus
        self.bus = bus
        self.request = request
        self.resume_run_id = resume_run_id
        self.resumed_by = resumed_by
        self.fixture_timeout_s = fixture_timeout_s
        #: IMU data (s) that may wait in memory for the database ([storage] raw_buffer_s).
        self.raw_buffer_s = raw_buffer_s
        self.units: list[UnitRun] = []
        self.fixture_run_id: int | None = None
        self.done = asyncio.Event()
        self.final: RunOutcome | None = None
        self._abort: tuple[str, str] | None = None
        self._prepared = False

    # -- what the station, the panel and the CLI read ------------------------------------

    @property
    def lead(self) -> UnitRun | None:
        """The unit of the lowest occupied slot: the one-unit view of the fixture run."""
        return self.units[0] if self.units else None

    @property
    def run_ids(self) -> list[int]:
        return [u.run_id for u in self.units if u.run_id is not None]

    @property
    def run_id(self) -> int | None:
        """The lead unit's run id (the one `prepare` returns), or the run to resume."""
        lead = self.lead
        return lead.run_id if lead is not None else self.resume_run_id

    @property
    def profile(self) -> Profile:
        """The profile of the fixture run's motion program (its units share it)."""
        lead = self.lead
        if lead is None or lead.ctx is None:
            raise RuntimeError("the run is not prepared yet: call prepare()")
        return lead.ctx.profile

    @property
    def finals(self) -> list[RunOutcome]:
        return [u.final for u in self.units if u.final is not None]

    def request_abort(self, by: str, reason: str) -> None:
        """Ask the run to stop; it stops the fixture and ends ABORTED with this reason."""
        if self._abort is None:
            self._abort = (by, reason)

    def snapshot(self) -> dict[str, Any]:
        """The lead unit's view (the one-slot panel) and `units`, one entry per slot."""
        lead = self.lead
        if lead is None:
            serial = next((s for s in self.request.serials if s), "") if self.request else ""
            return {"run_id": self.run_id, "serial": serial, "state": RunState.STARTING,
                    "step": "starting", "tiles": [], "time_left_s": 0.0,
                    "fixture": {"inner": None, "outer": None}, "imu": {}, "outcome": None,
                    "reasons": [], "needs_approval": [], "instructions": [], "warnings": [],
                    "duration_s": 0.0, "schedule": None, "fixture_run_id": None, "units": []}
        live = lead.live
        unit = lead.snapshot()
        warnings: dict[str, str] = {}
        for u in self.units:
            warnings.update(u.live.warnings)
        return {
            "run_id": lead.run_id,
            "serial": lead.serial,
            "state": live.state,
            "step": live.step,
            "tiles": unit["tiles"],
            "time_left_s": max(0.0, live.time_left_s),
            "fixture": dict(live.fixture_angles),
            "imu": unit["imu"],
            "outcome": live.outcome,
            "reasons": list(live.reasons),
            "needs_approval": list(live.approval),
            "instructions": list(live.instructions),
            "warnings": list(warnings.values()),
            "duration_s": lead.duration_s,
            "schedule": None if live.schedule is None else live.schedule.summary(),
            "fixture_run_id": self.fixture_run_id,
            "units": [u.snapshot() for u in self.units],
        }

    # -- set-up -----------------------------------------------------------------------

    async def prepare(self) -> int:
        """Create the fixture run and its units' run rows (or load the interrupted runs to
        resume); returns the lead unit's run id. Idempotent."""
        if not self._prepared:
            if self.request is not None:
                await self._create(self.request)
            else:
                await self._load_for_resume()
            self._prepared = True
        run_id = self.run_id
        assert run_id is not None
        return run_id

    async def _create(self, r: RunRequest) -> None:
        p = r.profile
        slots = [(i, s.strip()) for i, s in enumerate(r.serials, start=1) if s and s.strip()]
        units = [UnitRun(i, self.db, self.imus[i - 1], self.bus,
                         raw_buffer_s=self.raw_buffer_s) for i, _ in slots]
        truths = r.sim_truths or (None,) * len(r.serials)
        rows = [u.new_run(serial, r.operator, r.station_name, r.site, p, model=r.model,
                          sim_truth=truths[i - 1], station_config=r.station_config)
                for u, (i, serial) in zip(units, slots, strict=True)]

        def write(conn: Any) -> tuple[int, list[int]]:
            fid = runs_store.create_fixture_run(conn, r.station_name, r.site, len(r.serials))
            ids = [runs_store.create_run(conn, _with_fixture_run(row, fid)) for row in rows]
            return fid, ids

        self.fixture_run_id, ids = await units[0].store.write(write)
        for u, (_, serial), run_id in zip(units, slots, ids, strict=True):
            u.created(run_id, serial, r.operator, p, r.site)
        self.units = units

    async def _load_for_resume(self) -> None:
        run_id = self.resume_run_id
        assert run_id is not None
        run = runs_store.get_run(self.db, run_id)
        if run is None:
            raise ValueError(f"no run {run_id} in {self.db.path}")
        siblings = runs_store.fixture_run_siblings(self.db, run_id) or [run]
        todo = [s for s in siblings if s["status"] in ("interrupted", "running")]
        if not any(s["id"] == run_id for s in todo):
            raise ValueError(f"run {run_id} is {run['status']}, not interrupted: "
                             "only an interrupted run can be resumed")
        units = []
        for s in todo:
            slot = int(s.get("slot") or 1)
            if slot > len(self.imus):
                raise ValueError(f"run {s['id']} was in slot {slot}, but this station has "
                                 f"{len(self.imus)} slots: resume it on its own station")
            u = UnitRun(slot, self.db, self.imus[slot - 1], self.bus,
                        raw_buffer_s=self.raw_buffer_s)
            await u.prepare_resume(s, self.resumed_by or "")
            units.append(u)
        self.fixture_run_id = run.get("fixture_run_id")
        self.units = units

    # -- main -------------------------------------------------------------------------

    async def execute(self) -> RunOutcome:
        try:
            await self.prepare()
            for u in self.units:
                await u.start()
            self.fixture.on_link_event = lambda e: SequencePass.emit(  # retries: run events
                self._active(), "fixture", e.message, level="warning", link_event=e.kind,
                **e.data)
            await self._run()
        except RunAborted as e:
            await self._abort_all(e.by, e.reason)
        except RunFailed as e:
            await self._safe_stop()
            for u in self._active():
                await u.fail(str(e))
        except SequenceFailed as e:  # a fixture fault outside a sequence (homing, ...)
            await self._abort_all("fixture", str(e))
        except StorageFailed as e:  # a write that failed, a full disk: resumable
            await self._abort_all("database", str(e))
        except AllUnitsEnded:
            await self._safe_stop()
        except asyncio.CancelledError:
            if self._abort is not None:
                task = asyncio.current_task()
                if task is not None:
                    task.uncancel()  # the abort is handled here: let the clean-up await
                await self._abort_all(*self._abort)
            else:
                # The station is shutting down: leave the runs resumable.
                await self._safe_stop()
                for u in self.units:
                    u.interrupt()
                raise
        except Exception as e:  # a bug or an unforeseen failure: never lose the run
            log.exception("fixture run %s failed", self.fixture_run_id)
            await self._abort_all("station", f"station error: {e}")
        finally:
            self.fixture.on_link_event = None
            for u in self.units:
                await u.stop_recording()
        lead = self.lead
        if lead is None or lead.final is None:
            raise RuntimeError("the fixture run ended without an outcome for its units")
        self.final = lead.final
        self.done.set()
        return lead.final

    def _active(self) -> list[UnitRun]:
        return [u for u in self.units if u.active]

    async def _guard(self, step: Awaitable[T]) -> T:
        """A fixture/IMU step, after checking for an abort request (station.runner.faults)."""
        if self._abort is not None:
            if asyncio.iscoroutine(step):
                step.close()
            raise RunAborted(*self._abort)
        return await guard(step)

    async def _drop(self, u: UnitRun, e: BaseException) -> None:
        """One unit leaves the fixture run: its IMU is lost (ABORTED) or one of its
        sequences failed too often (FAIL); the others go on."""
        if not u.active:
            return
        if isinstance(e, RunAborted):
            await u.abort(e.by, e.reason)
        else:
            await u.fail(str(e))
        if not self._active():
            raise AllUnitsEnded()

    def _set_state(self, state: RunState, step: str) -> None:
        for u in self._active():
            u.live.set_state(state, step)

    async def _run(self) -> None:
        steps = SequencePass(self.profile, self.fixture, self._guard, self._drop,
                             fixture_timeout_s=self.fixture_timeout_s)
        await self._first_data(steps)
        await self._home()
        await steps.run(Phase.CALIBRATION, self._active(), self._sequences_to_run())
        solved = await self._solve()
        verify = [u for u, (_, table) in solved.items()
                  if self.profile.verification and (table.passed or table.awaiting_approval)]
        if verify:
            for u in verify:
                u.live.set_state(RunState.VERIFICATION,
                                 "verification pass with the new coefficients")
            await self._guard(self.fixture.home(timeout_s=self.fixture_timeout_s))
            keys = set(self.profile.sequence_keys())
            await steps.run(Phase.VERIFICATION, verify, {u: set(keys) for u in verify})
        for u, (result, table) in solved.items():
            if u.active:
                await self._finish(u, result, table, verified=u in verify)

    async def _first_data(self, steps: SequencePass) -> None:
        """Each unit mounted and its IMU data arriving."""
        units = self._active()
        for u in units:
            u.live.instruct(f"Mount unit {u.serial} in slot {u.slot} of the fixture and close "
                            "the door.")
        self._set_state(RunState.STARTING, "waiting for IMU data")

        async def first_data(u: UnitRun) -> None:
            assert u.recorder is not None
            await self._guard(u.recorder.wait_first())
            u.session_started()
            u.live.instructions = []

        await steps.each(units, first_data)

    async def _home(self) -> None:
        """Fault reset, enable and home the fixture; record which fixture it is."""
        self._set_state(RunState.HOMING, "enabling and homing the fixture")
        await self._guard(self.fixture.fault_reset())
        await self._guard(self.fixture.enable())
        await self._guard(self.fixture.home(timeout_s=self.fixture_timeout_s))
        # Which fixture calibrated the unit, for its certificate (station/certificate.py).
        st = await self._guard(self.fixture.status())
        SequencePass.emit(self._active(), "fixture",
                          f"fixture homed (device {st.device_id}, firmware "
                          f"{st.firmware_version}, register map v{st.map_version})",
                          device_id=st.device_id, firmware_version=st.firmware_version,
                          map_version=st.map_version)

    def _sequences_to_run(self) -> dict[UnitRun, set[str]]:
        """Per unit, the calibration sequences it lacks (a resumed run keeps its ok
        attempts); its tiles show which."""
        p = self.profile
        keys = p.sequence_keys()
        todo: dict[UnitRun, set[str]] = {}
        for u in self._active():
            assert u.ctx is not None
            done = runs_store.completed_sequences(self.db, u.ctx.run_id)
            for i, (k, s) in enumerate(zip(keys, p.sequences, strict=True)):
                u.live.tiles[k] = {"key": k, "id": s.id, "position": i,
                                   "state": TileState.DONE if k in done else TileState.PENDING,
                                   "attempt": done[k]["attempt"] if k in done else 0,
                                   "reused": k in done}
            todo[u] = {k for k in keys if k not in done}
        return todo

    async def _solve(self) -> dict[UnitRun, tuple[ProcessResult, VerdictTable]]:
        """Each unit's calibration solved from its stored raw data and judged; a unit whose
        data cannot be solved FAILs."""
        self._set_state(RunState.PROCESSING, "solving for the calibration coefficients")
        solved = {}
        for u in self._active():
            assert u.finisher is not None
            try:
                result = await u.finisher.solve()
            except RunFailed as e:
                await u.fail(str(e))
                continue
            u.finisher.keep(result)
            solved[u] = (result, judge(self.profile, result))
            if not result.consistent:
                u.live.emit("fault", "the residual chi-square test flags an inconsistent fit "
                            f"(chi2 {result.chi2:.1f} on {result.dof} dof)", level="warning")
        return solved

    async def _finish(self, u: UnitRun, result: ProcessResult, table: VerdictTable, *,
                      verified: bool) -> None:
        """Store a unit's result (with its verification pass, judged again) and end it."""
        assert u.finisher is not None
        if verified:
            try:
                ver = await u.finisher.solve(Phase.VERIFICATION, result.coefficients)
            except RunFailed as e:
                await u.fail(str(e))
                return
            left = {n: float(ver.errors[n]) - float(result.errors[n]) for n in result.errors}
            table = judge(self.profile, result, verification_left=left)
            await u.finisher.store_verification(ver, left, table)
        outcome = await u.finisher.store_result(result, table)
        u.live.approval = [c.reason for c in table.needs_approval] \
            if table.awaiting_approval else []
        u.end(outcome, table.reasons, table)

    # -- endings ----------------------------------------------------------------------

    async def _safe_stop(self) -> None:
        with contextlib.suppress(Exception):
            await asyncio.wait_for(self.fixture.stop(), 5.0)

    async def _abort_all(self, by: str, reason: str) -> None:
        await self._safe_stop()
        if not self.units:
            raise RunAborted(by, reason)
        for u in self._active():
            await u.abort(by, reason)


class AllUnitsEnded(Exception):
    """Every unit of the fixture run has ended on its own: the motion stops."""


def _with_fixture_run(row: runs_store.NewRun, fixture_run_id: int) -> runs_store.NewRun:
    return replace(row, fixture_run_id=fixture_run_id)
