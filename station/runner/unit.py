"""One unit's part of a fixture run: its run row, its IMU data, its tiles and its ending.

A fixture run (station.runner.run.CalibrationRun) turns the units of all its slots with
one motion program; each unit has a `UnitRun` with everything a one-unit run has: its
own run row (linked to the fixture run, migration 0007), its own `Recorder` on its IMU,
its `LiveRun` (state, tiles, events stored with its run), its `Finisher` and its own
outcome. A unit whose IMU is lost, or whose sequence fails too often, ends on its own
(`end`); the others go on.
"""

from __future__ import annotations

import logging
from typing import Any

from station import __version__
from station.config import Profile, config_hash, profile_from_dict
from station.imu.stream import ImuBlock, ImuStream
from station.runner.capture import Recorder
from station.runner.context import RunContext
from station.runner.events import EventBus
from station.runner.finish import Finisher, RunOutcome
from station.runner.jsonable import jsonable
from station.runner.live import LiveRun
from station.runner.storage import RunStore
from station.srt.compensation import CoefficientSet
from station.srt.earth import Site
from station.states import Outcome, RunState, RunStatus
from station.store import disk
from station.store import runs as runs_store
from station.store.db import Database
from station.store.writer import is_disk_full

log = logging.getLogger(__name__)

#: IMU data (s) that may wait in memory while another program locks the database (about
#: 65 MB at 1 kHz): ten minutes of a real-time run, half a minute of a simulator at 20x.
RAW_BUFFER_S = 600.0


class UnitRun:
    """The unit in `slot` (from 1) read from `imu`; `prepare_new` or `prepare_resume`."""

    def __init__(self, slot: int, db: Database, imu: ImuStream, bus: EventBus, *,
                 raw_buffer_s: float = RAW_BUFFER_S) -> None:
        self.slot = slot
        self.raw_buffer_s = raw_buffer_s
        self.db = db
        self.imu = imu
        self.store = RunStore(db, on_stall=self._database_stalled)
        self.live = LiveRun(bus, self.store, self._sample_index)
        self.ctx: RunContext | None = None
        self.recorder: Recorder | None = None
        self.finisher: Finisher | None = None
        self.final: RunOutcome | None = None
        self.sequences_reused = 0
        self._duration_before = 0.0
        self._session_first: int | None = None
        self._serial = ""

    # -- what is read -------------------------------------------------------------------

    @property
    def run_id(self) -> int | None:
        return self.ctx.run_id if self.ctx is not None else None

    @property
    def serial(self) -> str:
        return self.ctx.serial if self.ctx is not None else self._serial

    @property
    def active(self) -> bool:
        """Still in the fixture run (not ended on its own)."""
        return self.final is None

    @property
    def duration_s(self) -> float:
        rec, ctx = self.recorder, self.ctx
        if rec is None or self._session_first is None or ctx is None:
            return self._duration_before
        return self._duration_before + (max(0, rec.end_index - self._session_first)
                                        / ctx.sample_rate_hz)

    def _sample_index(self) -> int | None:
        return self.recorder.end_index if self.recorder is not None else None

    def snapshot(self) -> dict[str, Any]:
        stats = self.imu.stats.as_dict()
        live = self.live
        return {
            "slot": self.slot, "run_id": self.run_id, "serial": self.serial,
            "state": live.state, "tiles": list(live.tiles.values()),
            "imu": {"rate_hz": stats.get("rate_hz"), "connected": stats.get("connected"),
                    "missing": stats.get("missing"), "crc_errors": stats.get("crc_errors"),
                    "last_error": stats.get("last_error")},
            "outcome": live.outcome, "reasons": list(live.reasons),
            "needs_approval": list(live.approval), "duration_s": self.duration_s,
        }

    # -- set-up -------------------------------------------------------------------------

    def new_run(self, serial: str, operator: str, station_name: str, site: Site,
                profile: Profile, *, model: str | None, sim_truth: dict[str, Any] | None,
                station_config: dict[str, Any] | None) -> runs_store.NewRun:
        """The run row of a new unit (written by the fixture run, with its siblings)."""
        self._serial = serial
        # The unit's current coefficients (nominal for a new unit), recorded with the run:
        # the raw data are stored uncompensated, so processing does not depend on them.
        current = runs_store.current_coefficients(self.db, serial)
        coefficients_in = (current["values"] if current is not None
                           else jsonable(CoefficientSet.nominal().as_dict()))
        return runs_store.NewRun(
            serial=serial, model=model or profile.model, station_name=station_name,
            site=site, operator=operator, profile_name=profile.name,
            profile_version=profile.version, profile=profile.as_dict(),
            profile_sha256=profile.sha256(), sample_rate_hz=float(self.imu.sample_rate_hz),
            software_version=__version__,
            config_hash=config_hash(profile.body, station_config or {}),
            sim_truth=sim_truth, coefficients_in=coefficients_in, slot=self.slot)

    def created(self, run_id: int, serial: str, operator: str, profile: Profile,
                site: Site) -> None:
        self.ctx = RunContext(run_id, serial, operator, profile, site,
                              float(self.imu.sample_rate_hz), resumed=False)
        self.live.run_id = run_id
        self.live.emit("state", f"run {run_id} started for {serial} by {operator} in slot "
                       f"{self.slot}", state=RunState.STARTING)

    async def prepare_resume(self, run: dict[str, Any], by: str) -> None:
        """Load the interrupted run `run` (a runs_store.get_run row) to continue it."""
        run_id = int(run["id"])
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
        self.ctx = ctx
        self.live.run_id = run_id
        self.live.emit("state", f"run {run_id} resumed by {by or ctx.operator}: "
                       f"{reused} completed sequences reused", state=RunState.STARTING,
                       reused=sorted(done))

    async def start(self) -> None:
        """Start recording the unit's IMU."""
        ctx = self.ctx
        assert ctx is not None
        p = ctx.profile
        self.finisher = Finisher(ctx, self.store, lambda: self.duration_s)
        # Enough for a shared window and for data arriving in bursts of minutes when
        # a simulator runs fast on a loaded machine (about 30 MB at 1 kHz).
        keep = ctx.samples(2 * p.window_s + p.still_timeout_s + 240.0)
        self.recorder = Recorder(self.store, ctx.run_id, self.imu,
                                 chunk_samples=ctx.samples(1.0), keep_samples=keep,
                                 buffer_samples=ctx.samples(self.raw_buffer_s),
                                 sample_rate_hz=ctx.sample_rate_hz,
                                 on_block=self._imu_health)
        await self.recorder.start()

    def session_started(self) -> None:
        """The first IMU data of this session have arrived: time counts from here."""
        assert self.recorder is not None
        self._session_first = self.recorder.end_index

    # -- endings ------------------------------------------------------------------------

    def end(self, outcome: Outcome, reasons: list[str], verdicts: Any = None) -> RunOutcome:
        """The unit's run has ended with `outcome` (already stored): show and keep it."""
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
        assert self.ctx is not None
        result = self.finisher.result if self.finisher is not None else None
        self.final = RunOutcome(self.ctx.run_id, self.serial, outcome, reasons, result,
                                self.duration_s, self.ctx.resumed, self.sequences_reused,
                                verdicts)
        return self.final

    async def abort(self, by: str, reason: str) -> RunOutcome:
        """Store and show the unit's run as ABORTED by `by` (the fixture is the caller's)."""
        self.live.step = f"aborting: {reason}"
        if by == "database":  # not the unit's fault: left to `calibrate --resume`
            self._leave_resumable(reason)
        elif self.finisher is not None:
            try:
                await self.finisher.store_abort(by, reason)
            except Exception:  # the database itself is the trouble: the run stays resumable
                log.exception("could not store the abort of run %s", self.run_id)
        self.live.emit("fault", f"run aborted by {by}: {reason}", level="error", by=by)
        final = self.end(Outcome.ABORTED, [reason])
        if by == "database":
            self.live.instructions = [
                f"The run stopped because its data could not be stored: {reason}",
                "Free space on the database's disk (or close the program that locks it), "
                "then resume the run: `srt-station calibrate --resume`, or Resume on this "
                "panel once the station has restarted."]
        return final

    async def fail(self, reason: str) -> RunOutcome:
        assert self.finisher is not None
        await self.finisher.store_failure(reason)
        return self.end(Outcome.FAIL, [reason])

    def _leave_resumable(self, reason: str) -> None:
        """The run stops for its storage (a failed write, a full disk): marked interrupted,
        one try, so that `calibrate --resume` completes it once the database is writable;
        if even that cannot be stored the run stays 'running', which resume takes too."""
        assert self.ctx is not None
        run_id, duration = self.ctx.run_id, self.duration_s

        def write(conn: Any) -> None:
            runs_store.abandon_running_sequences(conn, run_id, f"stopped: {reason}")
            runs_store.update_duration(conn, run_id, duration)
            runs_store.set_run_status(conn, run_id, RunStatus.INTERRUPTED)

        try:
            self.store.write_later(write)
        except Exception:
            log.exception("could not mark run %s interrupted", run_id)

    def interrupt(self) -> None:
        """The station stops with the run going on: leave it resumable."""
        if self.ctx is None or self.final is not None:
            return
        run_id, duration = self.ctx.run_id, self.duration_s

        def write(conn: Any) -> None:
            runs_store.update_duration(conn, run_id, duration)
            runs_store.set_run_status(conn, run_id, RunStatus.INTERRUPTED)

        try:
            self.store.write_later(write)
        except Exception:
            log.exception("could not mark run %s interrupted", run_id)

    async def stop_recording(self) -> None:
        if self.recorder is not None:
            try:
                await self.recorder.stop()
            except Exception:
                log.exception("the recorder of run %s did not stop cleanly", self.run_id)

    # -- health -------------------------------------------------------------------------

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
        rec = self.recorder
        buffered = rec.samples_waiting if rec is not None else self.store.buffered_samples
        if over:
            self.live.warn("storage", None)
            self.live.emit("storage", f"database {self.db.path} accepts writes again (they "
                           f"had waited {waited_s:.0f} s); the buffered IMU data are stored",
                           waited_s=waited_s)
            return
        room = f" of {rec.buffer_samples}" if rec is not None else ""
        cause = self.store.stall_error
        if cause is not None and is_disk_full(cause):
            what = (f"database {self.db.path} cannot be written: {disk.describe(self.db.path)}"
                    f" and the disk is full ({cause})")
        else:
            what = f"database {self.db.path} is locked by another program"
        message = (f"{what}: writes have waited {waited_s:.0f} s; {buffered}{room} IMU samples "
                   "are kept in memory meanwhile (the run goes on)")
        self.live.warn("storage", message)
        self.live.emit("storage", message, level="warning", waited_s=waited_s,
                       buffered_samples=buffered, disk_full=cause is not None
                       and is_disk_full(cause), free_bytes=_free(self.db.path))


def _free(path: str) -> int | None:
    try:
        return disk.free_bytes(path)
    except OSError:
        return None
