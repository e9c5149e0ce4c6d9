"""One calibration run of one unit: the state machine from "start" to PASS/FAIL.

States (station.states.RunState): starting -> homing -> sequences -> processing
[-> verification] -> finished, or -> aborted from anywhere. The modules of the runner:

- context.py  the run's frozen context (ids, profile, site, serial, sample rate), from
              `prepare()` on: a new run's row, or the interrupted run to resume;
- step.py     the sequences of a pass, each attempt (move, wait still, measure, check);
- finish.py   process the stored raw data, store coefficients + verdict table + outcome
              + outbox in one transaction (the judge is station.verdict);
- faults.py   what hardware trouble does (abort, repeat, fail);
- capture.py  the IMU data path (ring of recent samples, captures, raw chunks);
- storage.py  the writes, on the database's writer thread; live.py what watchers see.

What is stored when (nothing is kept only in memory):
- the run row at the start (profile, site, software version, config hash, sim truth);
- raw IMU samples in chunks of about one second as they arrive (station.runner.capture);
- each sequence attempt's row when it starts, its measurements when it ends;
- fixture commands, faults and state changes as events with the IMU sample index;
- at the end, in one transaction: coefficient set and verdicts, outcome, outbox row.

The emergency stop, a lost fixture link, a heartbeat fault, a lost IMU, a database that
stays locked until the raw-data buffer is full, and the operator's abort end the run as
ABORTED with who or what stopped it; the fixture is stopped. A crash leaves the run
'running'; the station marks it 'interrupted' at the next start and `resume` continues
with the first sequences without an ok attempt, after re-homing.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Awaitable
from dataclasses import dataclass
from typing import Any, TypeVar

from station import __version__
from station.config import Profile, config_hash, profile_from_dict
from station.fixture.interface import Fixture
from station.imu.stream import ImuBlock, ImuStream
from station.runner.capture import Recorder
from station.runner.context import RunContext
from station.runner.events import EventBus
from station.runner.faults import RunAborted, RunFailed, SequenceFailed, guard
from station.runner.finish import Finisher, RunOutcome
from station.runner.live import LiveRun
from station.runner.step import SequencePass, jsonable
from station.runner.storage import RunStore
from station.srt.compensation import CoefficientSet
from station.srt.earth import Site
from station.states import Outcome, Phase, RunState, RunStatus, TileState
from station.store import runs as runs_store
from station.store.db import Database
from station.verdict import judge

log = logging.getLogger(__name__)

T = TypeVar("T")

#: IMU data (s) that may wait in memory while another program locks the database (about
#: 65 MB at 1 kHz): ten minutes of a real-time run, half a minute of a simulator at 20x.
RAW_BUFFER_S = 600.0

__all__ = ["CalibrationRun", "RunAborted", "RunOutcome", "RunRequest", "SequenceFailed"]


@dataclass(frozen=True)
class RunRequest:
    serial: str
    operator: str
    station_name: str
    site: Site
    profile: Profile
    model: str | None = None
    sim_truth: dict[str, Any] | None = None
    station_config: dict[str, Any] | None = None  # body, for the config hash


class CalibrationRun:
    """Executes one run; `await run.execute()` returns the RunOutcome (never raises for
    hardware trouble: that becomes an ABORTED or FAIL outcome)."""

    def __init__(self, db: Database, fixture: Fixture, imu: ImuStream, bus: EventBus, *,
                 request: RunRequest | None = None, resume_run_id: int | None = None,
                 resumed_by: str | None = None, fixture_timeout_s: float = 120.0) -> None:
        if (request is None) == (resume_run_id is None):
            raise ValueError("give either a new run request or a run id to resume")
        self.db = db
        self.fixture = fixture
        self.imu = imu
        self.request = request
        self.resume_run_id = resume_run_id
        self.resumed_by = resumed_by
        self.fixture_timeout_s = fixture_timeout_s
        self.store = RunStore(db, on_stall=self._database_stalled)
        self.live = LiveRun(bus, self.store, self._sample_index)
        self.ctx: RunContext | None = None
        self.sequences_reused = 0
        self.done = asyncio.Event()
        self.final: RunOutcome | None = None
        self._abort: tuple[str, str] | None = None
        self._recorder: Recorder | None = None
        self._duration_before = 0.0
        self._session_first: int | None = None
        self._finisher: Finisher | None = None

    # -- what the station, the panel and the CLI read ------------------------------------

    @property
    def run_id(self) -> int | None:
        return self.ctx.run_id if self.ctx is not None else self.resume_run_id

    @property
    def serial(self) -> str:
        if self.ctx is not None:
            return self.ctx.serial
        return self.request.serial if self.request is not None else ""

    @property
    def profile(self) -> Profile:
        if self.ctx is None:
            raise RuntimeError("the run is not prepared yet: call prepare()")
        return self.ctx.profile

    @property
    def state(self) -> RunState:
        return self.live.state

    @property
    def step(self) -> str:
        return self.live.step

    @property
    def tiles(self) -> dict[str, dict[str, Any]]:
        return self.live.tiles

    @property
    def outcome(self) -> Outcome | None:
        return self.live.outcome

    @property
    def schedule(self) -> Any:
        return self.live.schedule

    def request_abort(self, by: str, reason: str) -> None:
        """Ask the run to stop; it stops the fixture and ends ABORTED with this reason."""
        if self._abort is None:
            self._abort = (by, reason)

    def snapshot(self) -> dict[str, Any]:
        stats = self.imu.stats.as_dict()
        live = self.live
        return {
            "run_id": self.run_id,
            "serial": self.serial,
            "state": live.state,
            "step": live.step,
            "tiles": list(live.tiles.values()),
            "time_left_s": max(0.0, live.time_left_s),
            "fixture": dict(live.fixture_angles),
            "imu": {"rate_hz": stats.get("rate_hz"), "connected": stats.get("connected"),
                    "missing": stats.get("missing"), "crc_errors": stats.get("crc_errors"),
                    "last_error": stats.get("last_error")},
            "outcome": live.outcome,
            "reasons": list(live.reasons),
            "needs_approval": list(live.approval),
            "instructions": list(live.instructions),
            "warnings": list(live.warnings.values()),
            "duration_s": self.duration_s,
            "schedule": None if live.schedule is None else {
                "duration_s": live.schedule.duration_s,
                "naive_duration_s": live.schedule.naive_duration_s,
                "shared_windows": live.schedule.shared_windows},
        }

    @property
    def duration_s(self) -> float:
        rec = self._recorder
        if rec is None or self._session_first is None or self.ctx is None:
            return self._duration_before
        return self._duration_before + (max(0, rec.end_index - self._session_first)
                                        / self.ctx.sample_rate_hz)

    def _sample_index(self) -> int | None:
        return self._recorder.end_index if self._recorder is not None else None

    # -- set-up -----------------------------------------------------------------------

    async def prepare(self) -> int:
        """Create the run row (or load the run to resume); returns the run id. Idempotent."""
        if self.ctx is None:
            self.ctx = await (self._create() if self.request is not None
                              else self._load_for_resume())
            self.live.run_id = self.ctx.run_id
            if self.request is not None:
                r = self.request
                self.live.emit("state", f"run {self.ctx.run_id} started for {r.serial} by "
                               f"{r.operator}", state=RunState.STARTING)
        return self.ctx.run_id

    async def _create(self) -> RunContext:
        r = self.request
        assert r is not None
        p = r.profile
        rate = float(self.imu.sample_rate_hz)
        # The unit's current coefficients (nominal for a new unit), recorded with the run:
        # the raw data are stored uncompensated, so processing does not depend on them.
        current = runs_store.current_coefficients(self.db, r.serial)
        coefficients_in = (current["values"] if current is not None
                           else jsonable(CoefficientSet.nominal().as_dict()))
        new = runs_store.NewRun(
            serial=r.serial, model=r.model or p.model, station_name=r.station_name,
            site=r.site, operator=r.operator, profile_name=p.name,
            profile_version=p.version, profile=p.as_dict(), profile_sha256=p.sha256(),
            sample_rate_hz=rate, software_version=__version__,
            config_hash=config_hash(p.body, r.station_config or {}),
            sim_truth=r.sim_truth, coefficients_in=coefficients_in)
        run_id = await self.store.write(lambda conn: runs_store.create_run(conn, new))
        return RunContext(run_id, r.serial, r.operator, p, r.site, rate, resumed=False)

    async def _load_for_resume(self) -> RunContext:
        run_id = self.resume_run_id
        assert run_id is not None
        run = runs_store.get_run(self.db, run_id)
        if run is None:
            raise ValueError(f"no run {run_id} in {self.db.path}")
        if run["status"] not in (RunStatus.INTERRUPTED, RunStatus.RUNNING):
            raise ValueError(f"run {run_id} is {run['status']}, not interrupted: "
                             "only an interrupted run can be resumed")
        ctx = RunContext(run_id, run["serial"], run["operator"],
                         profile_from_dict(run["profile"], f"run {run_id} profile"),
                         Site.from_dict(run["site"]), float(self.imu.sample_rate_hz),
                         resumed=True)
        self._duration_before = float(run["duration_s"] or 0.0)
        done = runs_store.completed_sequences(self.db, run_id)
        self.sequences_reused = reused = len(done)

        def mark(conn: Any) -> None:
            runs_store.abandon_running_sequences(conn, run_id,
                                                 "interrupted (station stopped or crashed)")
            runs_store.mark_resumed(conn, run_id, reused)

        await self.store.write(mark)
        self.live.run_id = run_id
        self.live.emit("state", f"run {run_id} resumed by {self.resumed_by or ctx.operator}: "
                       f"{reused} completed sequences reused", state=RunState.STARTING,
                       reused=sorted(done))
        return ctx

    # -- main -------------------------------------------------------------------------

    async def execute(self) -> RunOutcome:
        outcome: RunOutcome
        try:
            await self.prepare()
            ctx = self.ctx
            assert ctx is not None
            p = ctx.profile
            self._finisher = Finisher(ctx, self.store, lambda: self.duration_s)
            # Enough for a shared window and for data arriving in bursts of minutes when
            # a simulator runs fast on a loaded machine (about 30 MB at 1 kHz).
            keep = ctx.samples(2 * p.window_s + p.still_timeout_s + 240.0)
            self._recorder = Recorder(self.store, ctx.run_id, self.imu,
                                      chunk_samples=ctx.samples(1.0), keep_samples=keep,
                                      buffer_samples=ctx.samples(RAW_BUFFER_S),
                                      sample_rate_hz=ctx.sample_rate_hz,
                                      on_block=self._imu_health)
            await self._recorder.start()
            self.fixture.on_link_event = lambda e: self.live.emit(  # retries: run events
                "fixture", e.message, level="warning", link_event=e.kind, **e.data)
            outcome = await self._run(ctx, self._recorder, self._finisher)
        except RunAborted as e:
            outcome = await self._finish_aborted(e.by, e.reason)
        except RunFailed as e:
            await self._safe_stop()
            outcome = await self._fail(str(e))
        except SequenceFailed as e:  # a fixture fault outside a sequence (homing, ...)
            outcome = await self._finish_aborted("fixture", str(e))
        except asyncio.CancelledError:
            if self._abort is not None:
                task = asyncio.current_task()
                if task is not None:
                    task.uncancel()  # the abort is handled here: let the clean-up await
                outcome = await self._finish_aborted(*self._abort)
            else:
                # The station is shutting down: leave the run resumable.
                await self._safe_stop()
                self._interrupt()
                raise
        except Exception as e:  # a bug or an unforeseen failure: never lose the run
            log.exception("run %s failed", self.run_id)
            outcome = await self._finish_aborted("station", f"station error: {e}")
        finally:
            self.fixture.on_link_event = None
            if self._recorder is not None:
                with contextlib.suppress(Exception):
                    await self._recorder.stop()
        self.final = outcome
        self.done.set()
        return outcome

    async def _guard(self, step: Awaitable[T]) -> T:
        """A fixture/IMU step, after checking for an abort request (station.runner.faults)."""
        if self._abort is not None:
            if asyncio.iscoroutine(step):
                step.close()
            raise RunAborted(*self._abort)
        return await guard(step)

    async def _run(self, ctx: RunContext, rec: Recorder, finish: Finisher) -> RunOutcome:
        p, live = ctx.profile, self.live
        live.instruct(f"Mount unit {ctx.serial} on the fixture and close the door.")
        live.set_state(RunState.STARTING, "waiting for IMU data")
        await self._guard(rec.wait_first())
        self._session_first = rec.end_index
        live.instructions = []
        live.set_state(RunState.HOMING, "enabling and homing the fixture")
        await self._guard(self.fixture.fault_reset())
        await self._guard(self.fixture.enable())
        await self._guard(self.fixture.home(timeout_s=self.fixture_timeout_s))
        # Which fixture calibrated the unit, for its certificate (station/certificate.py).
        st = await self._guard(self.fixture.status())
        live.emit("fixture", f"fixture homed (device {st.device_id}, firmware "
                  f"{st.firmware_version}, register map v{st.map_version})",
                  device_id=st.device_id, firmware_version=st.firmware_version,
                  map_version=st.map_version)

        keys = p.sequence_keys()
        done = runs_store.completed_sequences(self.db, ctx.run_id)
        for i, (k, s) in enumerate(zip(keys, p.sequences, strict=True)):
            live.tiles[k] = {"key": k, "id": s.id, "position": i,
                             "state": TileState.DONE if k in done else TileState.PENDING,
                             "attempt": done[k]["attempt"] if k in done else 0,
                             "reused": k in done}
        todo = [(k, s) for k, s in zip(keys, p.sequences, strict=True) if k not in done]
        steps = SequencePass(ctx, self.fixture, rec, self.store, live, self._guard,
                             lambda: self.duration_s, fixture_timeout_s=self.fixture_timeout_s)
        if todo:
            await steps.run(Phase.CALIBRATION, todo)
        live.set_state(RunState.PROCESSING, "solving for the calibration coefficients")
        result = await finish.solve()
        finish.keep(result)
        table = judge(p, result)
        if not result.consistent:
            live.emit("fault", "the residual chi-square test flags an inconsistent fit "
                      f"(chi2 {result.chi2:.1f} on {result.dof} dof)", level="warning")
        if p.verification and (table.passed or table.awaiting_approval):
            live.set_state(RunState.VERIFICATION, "verification pass with the new coefficients")
            await self._guard(self.fixture.home(timeout_s=self.fixture_timeout_s))
            await steps.run(Phase.VERIFICATION, list(zip(keys, p.sequences, strict=True)))
            ver = await finish.solve(Phase.VERIFICATION, result.coefficients)
            left = {n: float(ver.errors[n]) - float(result.errors[n]) for n in result.errors}
            table = judge(p, result, verification_left=left)
            await finish.store_verification(ver, left, table)
        outcome = await finish.store_result(result, table)
        self.live.approval = [c.reason for c in table.needs_approval] \
            if table.awaiting_approval else []
        return self._end(outcome, table.reasons, table)

    def _imu_health(self, block: ImuBlock) -> None:
        """An event for every break in the IMU data (stored, with its sample index)."""
        if block.missing_before or block.crc_errors_before or block.reconnected_before:
            what = []
            if block.missing_before:
                what.append(f"{block.missing_before} samples missing")
            if block.crc_errors_before:
                what.append(f"{block.crc_errors_before} packets with CRC errors")
            if block.reconnected_before:
                what.append("link re-opened")
            self.live.emit("imu", f"IMU data broken before sample {block.first_index}: "
                           + ", ".join(what), level="warning", first_index=block.first_index,
                           missing=block.missing_before, crc_errors=block.crc_errors_before,
                           reconnected=block.reconnected_before)

    def _database_stalled(self, waited_s: float, over: bool) -> None:
        """A warning event while another process keeps the database locked."""
        rec = self._recorder
        buffered = self.store.buffered_samples
        if over:
            self.live.warn("storage", None)
            self.live.emit("storage", f"database {self.db.path} accepts writes again (they "
                           f"had waited {waited_s:.0f} s); the buffered IMU data are stored",
                           waited_s=waited_s)
            return
        room = f" of {rec.buffer_samples}" if rec is not None else ""
        message = (f"database {self.db.path} is locked by another program: writes have waited "
                   f"{waited_s:.0f} s; {buffered}{room} IMU samples are kept in memory "
                   "meanwhile (the run goes on)")
        self.live.warn("storage", message)
        self.live.emit("storage", message, level="warning", waited_s=waited_s,
                       buffered_samples=buffered)

    # -- endings ----------------------------------------------------------------------

    def _end(self, outcome: Outcome, reasons: list[str], verdicts: Any = None) -> RunOutcome:
        live = self.live
        live.outcome = outcome
        live.reasons = reasons
        live.state = RunState.FINISHED if outcome != Outcome.ABORTED else RunState.ABORTED
        live.emit("outcome", f"{outcome}" + (f": {'; '.join(reasons)}" if reasons else ""),
                  level="info" if outcome == Outcome.PASS else "error", outcome=outcome,
                  reasons=reasons)
        if outcome == Outcome.ABORTED:
            live.instructions = [f"Check the fixture and the IMU: {'; '.join(reasons)}",
                                 "Then start the run again."]
        run_id = self.run_id
        assert run_id is not None
        result = self._finisher.result if self._finisher is not None else None
        resumed = self.ctx.resumed if self.ctx is not None else self.request is None
        return RunOutcome(run_id, self.serial, outcome, reasons, result, self.duration_s,
                          resumed, self.sequences_reused, verdicts)

    async def _safe_stop(self) -> None:
        with contextlib.suppress(Exception):
            await asyncio.wait_for(self.fixture.stop(), 5.0)

    def _interrupt(self) -> None:
        if self.ctx is None:
            return
        run_id, duration = self.ctx.run_id, self.duration_s

        def write(conn: Any) -> None:
            runs_store.update_duration(conn, run_id, duration)
            runs_store.set_run_status(conn, run_id, RunStatus.INTERRUPTED)

        with contextlib.suppress(Exception):
            self.store.write_later(write)

    async def _finish_aborted(self, by: str, reason: str) -> RunOutcome:
        self.live.step = f"aborting: {reason}"
        await self._safe_stop()
        if self._finisher is None:
            raise RunAborted(by, reason)
        try:
            await self._finisher.store_abort(by, reason)
        except Exception:  # the database itself is the trouble: the run stays resumable
            log.exception("could not store the abort of run %s", self.run_id)
        self.live.emit("fault", f"run aborted by {by}: {reason}", level="error", by=by)
        return self._end(Outcome.ABORTED, [reason])

    async def _fail(self, reason: str) -> RunOutcome:
        assert self._finisher is not None
        await self._finisher.store_failure(reason)
        return self._end(Outcome.FAIL, [reason])
