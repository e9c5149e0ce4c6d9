"""One calibration run of one unit: the state machine from "start" to PASS/FAIL.

States: starting -> homing -> sequences -> processing [-> verification] -> finished,
or -> aborted from anywhere. Per sequence (tile states): pending -> moving -> settling ->
averaging -> rotating -> settling -> averaging -> done, or repeated / failed.

What is stored when (nothing is kept only in memory):
- the run row at the start (profile, site, software version, config hash, sim truth);
- raw IMU samples in chunks of about one second as they arrive (station.runner.capture);
- each sequence attempt's row when it starts, its measurements when it ends;
- fixture commands, faults and state changes as events with the IMU sample index;
- at the end, in one transaction: coefficient set, outcome and reasons, outbox row.

Failures: a sequence whose data fail a check (gap in the IMU counter or CRC errors in the
sequence, bad IMU status, motion in a window, a fixture fault that a reset clears) is
repeated up to the profile's `max_attempts`, then the run FAILs with the reason. The
emergency stop, a lost fixture link, a heartbeat fault, a lost IMU and the operator's
abort end the run as ABORTED with who or what stopped it; the fixture is stopped.
A crash leaves the run 'running'; the station marks it 'interrupted' at the next start and
`resume` continues with the first sequences without an ok attempt, after re-homing.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import uuid
from dataclasses import dataclass
from typing import Any

import numpy as np

from station import __version__
from station.config import Profile, config_hash
from station.fixture.errors import (
    FixtureConnectionError,
    FixtureError,
    FixtureEstop,
    FixtureFault,
)
from station.fixture.interface import Fixture, FixtureStatus
from station.fixture.registers import FAULT_ESTOP, FAULT_HEARTBEAT_LOST
from station.imu.stream import ImuBlock, ImuStream
from station.runner import limits as limits_mod
from station.runner.capture import Capture, ImuLost, Recorder
from station.runner.checks import stillness
from station.runner.events import Event, EventBus
from station.runner.schedule import PlannedSequence, Schedule, Timing, move_time, plan
from station.srt.compensation import CoefficientSet
from station.srt.earth import Site
from station.srt.measurements import MeasureOptions
from station.srt.pipeline import ProcessingOptions, SequenceData, measure_sequence, process
from station.srt.sequences import Sequence, fixture_moves
from station.srt.solver import SolveError
from station.store import events as ev_store
from station.store import raw as raw_store
from station.store import runs as runs_store
from station.store.db import Database

log = logging.getLogger(__name__)

TILE_STATES = ("pending", "moving", "settling", "averaging", "rotating", "done", "repeated",
               "failed")


class RunAborted(Exception):
    def __init__(self, by: str, reason: str) -> None:
        super().__init__(reason)
        self.by = by
        self.reason = reason


class SequenceFailed(Exception):
    """A sequence attempt's data or motion failed a check: repeat it."""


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


@dataclass(frozen=True)
class RunOutcome:
    run_id: int
    serial: str
    outcome: str
    reasons: list[str]
    result: dict[str, Any] | None
    duration_s: float
    resumed: bool
    sequences_reused: int


def _site_dict(site: Site) -> dict[str, Any]:
    d = {"latitude_deg": site.latitude_deg, "height_m": site.height_m,
         "fixture_heading_deg": site.fixture_heading_deg}
    if site.gravity_mps2 is not None:
        d["gravity_mps2"] = site.gravity_mps2
    return d


def _site_from(d: dict[str, Any]) -> Site:
    return Site(d["latitude_deg"], d.get("height_m", 0.0), d.get("fixture_heading_deg", 0.0),
                d.get("gravity_mps2"))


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
        self.bus = bus
        self.request = request
        self.resume_run_id = resume_run_id
        self.resumed_by = resumed_by
        self.fixture_timeout_s = fixture_timeout_s
        self.run_id: int | None = resume_run_id
        self.state = "starting"
        self.step = "starting"
        self.tiles: dict[str, dict[str, Any]] = {}
        self.outcome: str | None = None
        self.reasons: list[str] = []
        self.instructions: list[str] = []
        self.fixture_angles: dict[str, float] = {"inner": 0.0, "outer": 0.0}
        self.schedule: Schedule | None = None
        self.sequences_reused = 0
        self.result: dict[str, Any] | None = None
        self._abort: tuple[str, str] | None = None
        self._recorder: Recorder | None = None
        self._duration_before = 0.0
        self._session_first: int | None = None
        self._planned_left = 0.0
        self.done = asyncio.Event()
        self.final: RunOutcome | None = None
        self._prepared = False
        self.serial = request.serial if request is not None else ""
        self.resumed = request is None

    # -- public -----------------------------------------------------------------------

    def request_abort(self, by: str, reason: str) -> None:
        """Ask the run to stop; it stops the fixture and ends ABORTED with this reason."""
        if self._abort is None:
            self._abort = (by, reason)

    def snapshot(self) -> dict[str, Any]:
        stats = self.imu.stats.as_dict()
        return {
            "run_id": self.run_id,
            "serial": self.serial,
            "state": self.state,
            "step": self.step,
            "tiles": list(self.tiles.values()),
            "time_left_s": max(0.0, self._planned_left),
            "fixture": dict(self.fixture_angles),
            "imu": {"rate_hz": stats.get("rate_hz"), "connected": stats.get("connected"),
                    "missing": stats.get("missing"), "crc_errors": stats.get("crc_errors"),
                    "last_error": stats.get("last_error")},
            "outcome": self.outcome,
            "reasons": list(self.reasons),
            "instructions": list(self.instructions),
            "duration_s": self.duration_s,
            "schedule": None if self.schedule is None else {
                "duration_s": self.schedule.duration_s,
                "naive_duration_s": self.schedule.naive_duration_s,
                "shared_windows": self.schedule.shared_windows},
        }

    @property
    def duration_s(self) -> float:
        rec = self._recorder
        if rec is None or self._session_first is None:
            return self._duration_before
        return self._duration_before + max(0, rec.end_index - self._session_first) / self.rate

    # -- events -----------------------------------------------------------------------

    def _emit(self, kind: str, message: str, *, level: str = "info", store: bool = True,
              **data: Any) -> None:
        idx = self._recorder.end_index if self._recorder is not None else None
        e = Event(kind, message, self.run_id, level, idx, data)
        if store and self.run_id is not None:
            try:
                with self.db.write() as conn:
                    ev_store.add_event(conn, run_id=self.run_id, kind=kind, message=message,
                                       level=level, sample_index=idx, data=data, ts=e.ts)
            except Exception:  # an event must never take the run down
                log.exception("could not store event %s", message)
        self.bus.publish(e)

    def _set_state(self, state: str, step: str) -> None:
        self.state = state
        self.step = step
        self._emit("state", step, state=state)

    def _tile(self, key: str, state: str, **extra: Any) -> None:
        t = self.tiles.get(key)
        if t is None:
            return
        t["state"] = state
        t.update(extra)
        self._emit("sequence", f"sequence {t['id']} ({key}): {state}", store=False,
                   key=key, state=state, **extra)

    def _progress(self, step: str) -> None:
        self.step = step
        self._emit("progress", step, store=False, time_left_s=self._planned_left,
                   duration_s=self.duration_s)

    # -- set-up -----------------------------------------------------------------------

    def _create(self) -> None:
        r = self.request
        assert r is not None
        p = r.profile
        # The unit's current coefficients (nominal for a new unit), recorded with the run:
        # the raw data are stored uncompensated, so processing does not depend on them.
        current = runs_store.current_coefficients(self.db, r.serial)
        coefficients_in = (current["values"] if current is not None
                           else _jsonable(CoefficientSet.nominal().as_dict()))
        with self.db.write() as conn:
            self.run_id = runs_store.create_run(conn, runs_store.NewRun(
                serial=r.serial, model=r.model or p.model, station_name=r.station_name,
                site=_site_dict(r.site), operator=r.operator, profile_name=p.name,
                profile_version=p.version, profile=p.as_dict(), profile_sha256=p.sha256(),
                sample_rate_hz=float(self.imu.sample_rate_hz), software_version=__version__,
                config_hash=config_hash(p.body, r.station_config or {}),
                sim_truth=r.sim_truth, coefficients_in=coefficients_in,
            ))
        self.profile = p
        self.site = r.site
        self.serial = r.serial
        self.operator = r.operator
        self.resumed = False
        self._emit("state", f"run {self.run_id} started for {r.serial} by {r.operator}",
                   state="starting")

    def _load_for_resume(self) -> None:
        from station.config import profile_from_dict

        run = runs_store.get_run(self.db, self.resume_run_id)  # type: ignore[arg-type]
        if run is None:
            raise ValueError(f"no run {self.resume_run_id} in {self.db.path}")
        if run["status"] not in ("interrupted", "running"):
            raise ValueError(f"run {self.resume_run_id} is {run['status']}, not interrupted: "
                             "only an interrupted run can be resumed")
        self.profile = profile_from_dict(run["profile"], f"run {self.run_id} profile")
        self.site = _site_from(run["site"])
        self.serial = run["serial"]
        self.operator = run["operator"]
        self.resumed = True
        self._duration_before = float(run["duration_s"] or 0.0)
        done = runs_store.completed_sequences(self.db, self.run_id)  # type: ignore[arg-type]
        self.sequences_reused = len(done)
        with self.db.write() as conn:
            runs_store.abandon_running_sequences(conn, self.run_id,  # type: ignore[arg-type]
                                                 "interrupted (station stopped or crashed)")
            runs_store.mark_resumed(conn, self.run_id, self.sequences_reused)  # type: ignore[arg-type]
        self._emit("state", f"run {self.run_id} resumed by {self.resumed_by or self.operator}: "
                   f"{self.sequences_reused} completed sequences reused", state="starting",
                   reused=sorted(done))

    @property
    def rate(self) -> float:
        return float(self.imu.sample_rate_hz)

    def _n(self, seconds: float) -> int:
        return max(1, round(seconds * self.rate))

    # -- main -------------------------------------------------------------------------

    def prepare(self) -> int:
        """Create the run row (or load the run to resume); returns the run id. Idempotent."""
        if not self._prepared:
            if self.request is not None:
                self._create()
            else:
                self._load_for_resume()
            self._prepared = True
        assert self.run_id is not None
        return self.run_id

    async def execute(self) -> RunOutcome:
        try:
            self.prepare()
            p = self.profile
            # Enough for a shared window and for data arriving in bursts of minutes when
            # a simulator runs fast on a loaded machine (about 30 MB at 1 kHz).
            keep = self._n(2 * p.window_s + p.still_timeout_s + 240.0)
            self._recorder = Recorder(self.db, self.run_id, self.imu,  # type: ignore[arg-type]
                                      chunk_samples=self._n(1.0), keep_samples=keep,
                                      on_block=self._imu_health)
            await self._recorder.start()
            self.fixture.on_link_event = lambda e: self._emit(  # retries become run events
                "fixture", e.message, level="warning", link_event=e.kind, **e.data)
            outcome = await self._run()
        except RunAborted as e:
            outcome = await self._finish_aborted(e.by, e.reason)
        except _RunFailed as e:
            await self._safe_stop()
            outcome = await self.fail_run(str(e))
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
            self._emit("imu", f"IMU data broken before sample {block.first_index}: "
                       + ", ".join(what), level="warning", first_index=block.first_index,
                       missing=block.missing_before, crc_errors=block.crc_errors_before,
                       reconnected=block.reconnected_before)

    def _interrupt(self) -> None:
        if self.run_id is None:
            return
        with contextlib.suppress(Exception), self.db.write() as conn:
            runs_store.update_duration(conn, self.run_id, self.duration_s)
            runs_store.set_run_status(conn, self.run_id, "interrupted")

    def _check_abort(self) -> None:
        if self._abort is not None:
            raise RunAborted(*self._abort)

    async def _guard(self, coro: Any) -> Any:
        """Run a fixture/IMU step, turning hardware failures into abort or retry."""
        self._check_abort()
        try:
            return await coro
        except FixtureEstop as e:
            raise RunAborted("estop", str(e)) from e
        except FixtureFault as e:
            if e.code == FAULT_HEARTBEAT_LOST:
                raise RunAborted("heartbeat", str(e)) from e
            if e.code == FAULT_ESTOP:
                raise RunAborted("estop", str(e)) from e
            raise SequenceFailed(str(e)) from e
        except FixtureConnectionError as e:
            raise RunAborted("fixture", f"lost the fixture connection: {e}") from e
        except FixtureError as e:
            raise RunAborted("fixture", str(e)) from e
        except ImuLost as e:
            raise RunAborted("imu", f"lost the IMU: {e}") from e

    async def _run(self) -> RunOutcome:
        p = self.profile
        rec = self._recorder
        assert rec is not None
        self.instructions = [f"Mount unit {self.serial} on the fixture and close the door."]
        self._emit("instruction", self.instructions[0])
        self._set_state("starting", "waiting for IMU data")
        await self._guard(rec.wait_first())
        self._session_first = rec.end_index
        self.instructions = []
        self._set_state("homing", "enabling and homing the fixture")
        await self._guard(self.fixture.fault_reset())
        await self._guard(self.fixture.enable())
        await self._guard(self.fixture.home(timeout_s=self.fixture_timeout_s))
        self._emit("fixture", "fixture homed")

        keys = p.sequence_keys()
        done = runs_store.completed_sequences(self.db, self.run_id)  # type: ignore[arg-type]
        for i, (k, s) in enumerate(zip(keys, p.sequences, strict=True)):
            self.tiles[k] = {"key": k, "id": s.id, "position": i,
                             "state": "done" if k in done else "pending",
                             "attempt": done[k]["attempt"] if k in done else 0,
                             "reused": k in done}
        todo = [(k, s) for k, s in zip(keys, p.sequences, strict=True) if k not in done]
        if todo:
            await self._sequences("calibration", todo)
        self._set_state("processing", "solving for the calibration coefficients")
        result, reasons = await self._process()
        if p.verification and not reasons:
            reasons += await self._verification(result)
        return self._finish(result, reasons)

    async def _sequences(self, phase: str, todo: list[tuple[str, Sequence]]) -> None:
        p = self.profile
        timing = Timing.from_profile(p)
        seqs = [s for _, s in todo]
        st = await self._guard(self.fixture.status())
        home = (st.inner.act_pos_deg, st.outer.act_pos_deg)
        sched = plan(seqs, timing, optimise=p.optimise_schedule, home=home)
        if phase == "calibration":
            self.schedule = sched
            self._emit("state", "schedule: " + sched.describe(), state=self.state,
                       duration_s=sched.duration_s, naive_duration_s=sched.naive_duration_s)
        self._set_state("sequences" if phase == "calibration" else "verification",
                        f"{len(seqs)} sequences to run ({phase})")
        # PlannedSequence keys are s<i> of `todo`; map them to the run's keys.
        real_key = {f"s{i}": k for i, (k, _) in enumerate(todo)}
        self._planned_left = sched.duration_s
        prev: tuple[Capture, tuple[int, int], tuple[float, float]] | None = None
        for item in sched.items:
            key = real_key[item.key]
            attempts = runs_store.attempts_so_far(self.db, self.run_id, phase, key)  # type: ignore[arg-type]
            last_reason = ""
            while True:
                attempt = attempts + 1
                if attempt > p.max_attempts:
                    if phase == "calibration":
                        self._tile(key, "failed", attempt=attempts, reason=last_reason)
                    raise _RunFailed(
                        f"sequence {item.sequence.id} ({key}) failed {p.max_attempts} times; "
                        f"last: {last_reason}"
                    )
                share = prev if (item.shares_start_window and prev is not None) else None
                try:
                    prev = await self._one_sequence(phase, key, item, attempt, share)
                    break
                except SequenceFailed as e:
                    last_reason = str(e)
                    attempts = attempt
                    prev = None
                    self._emit("fault", f"sequence {item.sequence.id} ({key}) attempt "
                               f"{attempt} failed: {e}; repeating", level="warning")
                    if phase == "calibration":
                        self._tile(key, "repeated", attempt=attempt, reason=str(e))
                    await self._recover_fixture()
            self._planned_left = max(0.0, self._planned_left - item.duration_s)

    async def _recover_fixture(self) -> None:
        """After a fixture fault: stop, reset, enable again (an e-stop aborts instead)."""
        await self._guard(self.fixture.stop())
        await self._guard(self.fixture.fault_reset())
        await self._guard(self.fixture.enable())
        self._emit("fixture", "fixture fault reset and drives enabled")

    async def _wait_still(self, what: str) -> int:
        """Settle, then wait for a still block of data; returns the first index after it."""
        p = self.profile
        rec = self._recorder
        assert rec is not None
        i = rec.end_index + self._n(p.settle_s)
        await self._guard(rec.wait_for_index(i))
        still_n = self._n(p.still_window_s)
        give_up = i + self._n(p.still_timeout_s)
        while True:
            await self._guard(rec.wait_for_index(i + still_n))
            t, g, v, missing = rec.recent(i, i + still_n)
            s = stillness(t, g, v, max_rate_dps=p.still_gyro_dps,
                          max_accel_std_mps2=p.still_accel_mps2)
            if s.still and missing == 0:
                return i + still_n
            if i + still_n >= give_up:
                raise SequenceFailed(f"the unit did not come to rest {what} within "
                                     f"{p.still_timeout_s:g} s ({s.describe()})")
            i += still_n

    async def _move_to(self, inner: float, outer: float, frm: tuple[float, float]) -> None:
        p = self.profile
        f = self.fixture
        assert self._recorder is not None
        i_cmd = self._recorder.end_index
        self._emit("fixture", f"move to inner {inner:g}, outer {outer:g} deg", inner_deg=inner,
                   outer_deg=outer)
        await self._guard(f.move_absolute("inner", inner, p.travel_rate_dps, p.travel_acc_dps2))
        await self._guard(f.move_absolute("outer", outer, p.travel_rate_dps, p.travel_acc_dps2))
        # The axes turn about perpendicular axes at once: the IMU turns at least by the
        # larger of the two moves.
        angle = max(abs(inner - frm[0]), abs(outer - frm[1]))
        t = max(move_time(inner - frm[0], p.travel_rate_dps, p.travel_acc_dps2),
                move_time(outer - frm[1], p.travel_rate_dps, p.travel_acc_dps2))
        st, _ = await _both(self._guard(f.wait_in_position("both", self.fixture_timeout_s)),
                            self._wait_motion_seen(i_cmd, angle, t))
        self._fixture_status(st)

    async def _wait_motion_seen(self, i_from: int, angle_deg: float, move_s: float) -> None:
        """Wait until the IMU data from sample `i_from` show the fixture's turn by (about)
        `angle_deg`: the fixture's "in position" and the IMU samples travel on different
        links with different delays, and windows must come after the motion *in the
        data*, on the IMU clock."""
        if angle_deg < 1.0:
            return
        rec = self._recorder
        assert rec is not None
        need = angle_deg * 0.95 - 0.5
        seen = 0.0
        i = i_from
        limit = i_from + self._n(3.0 * move_s + self.profile.still_timeout_s + 120.0)
        step = self._n(0.05)
        while seen < need:
            if i >= limit:
                raise SequenceFailed(
                    f"the fixture reported the move done, but the IMU saw only {seen:.1f} of "
                    f"{angle_deg:.1f} deg of turn in samples {i_from}..{i}: check the unit "
                    "is fixed to the table"
                )
            await self._guard(rec.wait_for_index(min(i + step, limit)))
            j = min(rec.end_index, limit)
            _, g, _, _ = rec.recent(i, j)
            seen += float(np.degrees(np.linalg.norm(g, axis=1).sum()))
            i = j

    def _fixture_status(self, st: FixtureStatus) -> None:
        self.fixture_angles = {"inner": st.inner.act_pos_deg, "outer": st.outer.act_pos_deg}

    async def _one_sequence(
        self, phase: str, key: str, item: PlannedSequence, attempt: int,
        share: tuple[Capture, tuple[int, int], tuple[float, float]] | None,
    ) -> tuple[Capture, tuple[int, int], tuple[float, float]]:
        p = self.profile
        rec = self._recorder
        assert rec is not None
        seq = item.sequence
        n_win = self._n(p.window_s)
        spec = {**seq.as_dict(), "rate_dps": p.rate_dps, "shared_start_window": share is not None}
        with self.db.write() as conn:
            rid = runs_store.start_sequence(conn, self.run_id, phase=phase, seq_key=key,  # type: ignore[arg-type]
                                            seq_id=seq.id, position=item.position,
                                            attempt=attempt, spec=spec)
        tile = phase == "calibration"
        capture: Capture | None = None
        try:
            if share is not None:
                _, (w0, w1), _ = share
                capture = rec.begin(phase, key, attempt, w0)
                self._progress(f"sequence {seq.id}: start window shared with the previous one")
            else:
                if tile:
                    self._tile(key, "moving", attempt=attempt)
                self._progress(f"sequence {seq.id}: moving to inner {seq.inner_deg:g}, "
                               f"outer {seq.outer_deg:g} deg")
                st = await self._guard(self.fixture.status())
                tgt_i = _nearest(st.inner.act_pos_deg, seq.inner_deg)
                tgt_o = _nearest(st.outer.act_pos_deg, seq.outer_deg)
                await self._move_to(tgt_i, tgt_o, (st.inner.act_pos_deg, st.outer.act_pos_deg))
                if tile:
                    self._tile(key, "settling")
                w0 = await self._wait_still("before the start window")
                capture = rec.begin(phase, key, attempt, w0)
                if tile:
                    self._tile(key, "averaging")
                self._progress(f"sequence {seq.id}: averaging the start window")
                w1 = w0 + n_win
                await self._guard(rec.wait_for_index(w1))
            if tile:
                self._tile(key, "rotating", attempt=attempt)
            self._progress(f"sequence {seq.id}: rotating {seq.describe()}")
            # Rotations follow one another as soon as the fixture reports each done; the
            # IMU data must then show the whole turn before the end window is looked for
            # (the data arrive later than the fixture's status, on another link).
            i_first = rec.end_index
            total_deg = total_s = 0.0
            for m in fixture_moves(seq):
                self._emit("fixture", f"rotate {m.axis} by {m.delta_deg:+g} deg at "
                           f"{p.rate_dps:g} deg/s", axis=m.axis, delta_deg=m.delta_deg)
                await self._guard(self.fixture.move_relative(m.axis, m.delta_deg, p.rate_dps,
                                                             p.acc_dps2))
                mt = move_time(m.delta_deg, p.rate_dps, p.acc_dps2)
                total_deg += abs(m.delta_deg)
                total_s += mt
                st = await self._guard(self.fixture.wait_in_position(
                    m.axis, self.fixture_timeout_s + 3 * mt))
                self._fixture_status(st)
            await self._wait_motion_seen(i_first, total_deg, total_s)
            if tile:
                self._tile(key, "settling")
            e0 = await self._wait_still("after the rotations")
            if tile:
                self._tile(key, "averaging")
            self._progress(f"sequence {seq.id}: averaging the end window")
            e1 = e0 + n_win
            await self._guard(rec.wait_for_index(e1))
            rec.end(capture, e1)
            measurement, quality, windows = self._check_and_measure(capture, seq, (w0, w1),
                                                                    (e0, e1))
        except SequenceFailed as e:
            if capture is not None:
                rec.discard(capture)
            with self.db.write() as conn:
                runs_store.end_sequence(conn, rid, status="failed", failure_reason=str(e))
            raise
        except BaseException as e:
            if capture is not None:
                rec.discard(capture)
            with contextlib.suppress(Exception), self.db.write() as conn:
                runs_store.end_sequence(conn, rid, status="failed",
                                        failure_reason=f"stopped: {e}")
            raise
        with self.db.write() as conn:
            runs_store.end_sequence(conn, rid, status="ok", windows=windows,
                                    measurements=measurement, quality=quality)
            runs_store.update_duration(conn, self.run_id, self.duration_s)  # type: ignore[arg-type]
        if tile:
            self._tile(key, "done", attempt=attempt)
        self._emit("sequence", f"sequence {seq.id} ({key}) done, attempt {attempt}",
                   key=key, attempt=attempt, phase=phase)
        end_t = (windows[2], windows[3])
        return capture, (e0, e1), end_t

    def _check_and_measure(self, c: Capture, seq: Sequence, w: tuple[int, int],
                           e: tuple[int, int]) -> tuple[dict, dict, tuple[float, ...]]:
        p = self.profile
        if c.gaps:
            g = c.gaps[0]
            lost = sum(max(x.missing, 0) for x in c.gaps)
            crc = sum(x.crc_errors for x in c.gaps)
            raise SequenceFailed(
                f"IMU data broken inside the sequence: {lost} samples missing, {crc} CRC "
                f"errors (first at sample {g.index})"
            )
        if c.bad_status:
            raise SequenceFailed(f"IMU reported invalid sensor status in {c.bad_status} samples")
        idx, t, dth, dv = c.arrays()
        if len(idx) == 0 or idx[0] != w[0] or idx[-1] != e[1] - 1:
            have = f"samples {idx[0]}..{idx[-1]}" if len(idx) else "no samples"
            raise SequenceFailed(f"IMU data incomplete for the sequence: expected samples "
                                 f"{w[0]}..{e[1] - 1}, have {have}")
        quality: dict[str, Any] = {}
        for name, (a, b) in (("start_window", w), ("end_window", e)):
            sl = slice(a - w[0], b - w[0])
            s = stillness(t[sl], dth[sl], dv[sl], max_rate_dps=p.still_gyro_dps,
                          max_accel_std_mps2=p.still_accel_mps2)
            quality[name] = s.as_dict()
            if not s.still:
                raise SequenceFailed(f"motion during the {name.replace('_', ' ')}: "
                                     f"{s.describe()}")
        dt = 1.0 / self.rate
        windows = (float(t[0] - dt), float(t[w[1] - 1 - w[0]]),
                   float(t[e[0] - w[0]] - dt), float(t[-1]))
        data = SequenceData("m", seq, t, dth, dv, (windows[0], windows[1]),
                            (windows[2], windows[3]), p.rate_dps)
        m = measure_sequence(data, self.site, self._options())
        md = _jsonable(m.as_dict())
        quality["samples"] = len(t)
        quality["measure"] = _jsonable(getattr(m, "quality", {}) or {})
        return md, quality, windows

    def _options(self) -> ProcessingOptions:
        return ProcessingOptions(measure=MeasureOptions(averaging=self.profile.averaging),  # type: ignore[arg-type]
                                 max_iterations=self.profile.iterations)

    # -- end of run -------------------------------------------------------------------

    def _sequence_data(self, phase: str) -> list[SequenceData]:
        out = []
        keys = self.profile.sequence_keys()
        done = runs_store.completed_sequences(self.db, self.run_id, phase)  # type: ignore[arg-type]
        for k, s in zip(keys, self.profile.sequences, strict=True):
            r = done.get(k)
            if r is None:
                raise _RunFailed(f"sequence {s.id} ({k}) has no complete measurement")
            raw = raw_store.read_sequence(self.db, self.run_id, phase, k, r["attempt"])  # type: ignore[arg-type]
            out.append(SequenceData(k, s, raw.t, raw.dtheta, raw.dv,
                                    (r["start_t0"], r["start_t1"]), (r["end_t0"], r["end_t1"]),
                                    float(r["spec"].get("rate_dps", self.profile.rate_dps))))
        return out

    async def _process(self) -> tuple[Any, list[str]]:
        data = self._sequence_data("calibration")
        try:
            result = await asyncio.to_thread(process, data, self.site, self._options())
        except SolveError as e:
            raise _RunFailed(f"the measurements cannot be solved: {e}") from e
        reasons, table = limits_mod.evaluate(self.profile, result.errors, result.sigma,
                                             result.residual_rms_mps2)
        self.result = _jsonable(result.as_dict())
        self.result["limits"] = table
        if not result.consistent:
            self._emit("fault", "the residual chi-square test flags an inconsistent fit "
                       f"(chi2 {result.chi2:.1f} on {result.dof} dof)", level="warning")
        return result, reasons

    async def _verification(self, result: Any) -> list[str]:
        self._set_state("verification", "verification pass with the new coefficients")
        keys = self.profile.sequence_keys()
        await self._guard(self.fixture.home(timeout_s=self.fixture_timeout_s))
        await self._sequences("verification", list(zip(keys, self.profile.sequences,
                                                       strict=True)))
        data = self._sequence_data("verification")
        ver = await asyncio.to_thread(process, data, self.site, self._options(),
                                      result.coefficients)
        reasons, left = limits_mod.evaluate_verification(self.profile, result.errors, ver.errors)
        assert self.result is not None
        self.result["verification"] = {"errors_left": left, "reasons": reasons,
                                       "errors": ver.errors}
        with self.db.write() as conn:
            unit = runs_store.unit_by_serial(self.db, self.serial)
            runs_store.add_coefficient_set(
                conn, unit_id=int(unit["id"]), run_id=self.run_id, kind="verification",
                values=ver.coefficients.as_dict(), errors=left, sigma=_jsonable(ver.sigma),
                passed=not reasons)
        return reasons

    def _finish(self, result: Any, reasons: list[str]) -> RunOutcome:
        outcome = "FAIL" if reasons else "PASS"
        unit = runs_store.unit_by_serial(self.db, self.serial)
        assert unit is not None and self.result is not None
        with self.db.write() as conn:
            runs_store.add_coefficient_set(
                conn, unit_id=int(unit["id"]), run_id=self.run_id, kind="solved",
                values=_jsonable(result.coefficients.as_dict()), errors=result.errors,
                sigma=_jsonable(result.sigma), passed=not reasons)
            runs_store.finish_run(conn, self.run_id, outcome=outcome, reasons=reasons,  # type: ignore[arg-type]
                                  duration_s=self.duration_s, result=self.result)
            _outbox(conn, self.run_id)  # type: ignore[arg-type]
        return self._end(outcome, reasons)

    def _end(self, outcome: str, reasons: list[str]) -> RunOutcome:
        self.outcome = outcome
        self.reasons = reasons
        self.state = "finished" if outcome != "ABORTED" else "aborted"
        self._emit("outcome", f"{outcome}" + (f": {'; '.join(reasons)}" if reasons else ""),
                   level="info" if outcome == "PASS" else "error", outcome=outcome,
                   reasons=reasons)
        if outcome == "ABORTED":
            self.instructions = [f"Check the fixture and the IMU: {'; '.join(reasons)}",
                                 "Then start the run again."]
        return RunOutcome(self.run_id, self.serial, outcome, reasons,  # type: ignore[arg-type]
                          self.result, self.duration_s, self.resumed, self.sequences_reused)

    async def _safe_stop(self) -> None:
        with contextlib.suppress(Exception):
            await asyncio.wait_for(self.fixture.stop(), 5.0)

    async def _finish_aborted(self, by: str, reason: str) -> RunOutcome:
        self.step = f"aborting: {reason}"
        await self._safe_stop()
        if self.run_id is None:
            raise RunAborted(by, reason)
        with self.db.write() as conn:
            runs_store.abandon_running_sequences(conn, self.run_id, f"aborted: {reason}")
            runs_store.finish_run(conn, self.run_id, outcome="ABORTED",
                                  reasons=[reason], duration_s=self.duration_s,
                                  result=self.result, aborted_by=by)
        self._emit("fault", f"run aborted by {by}: {reason}", level="error", by=by)
        return self._end("ABORTED", [reason])

    async def fail_run(self, reason: str) -> RunOutcome:
        with self.db.write() as conn:
            runs_store.finish_run(conn, self.run_id, outcome="FAIL", reasons=[reason],  # type: ignore[arg-type]
                                  duration_s=self.duration_s, result=self.result)
            _outbox(conn, self.run_id)  # type: ignore[arg-type]
        return self._end("FAIL", [reason])


class _RunFailed(Exception):
    """The run cannot produce a result (a sequence failed too often): FAIL."""


async def _both(a: Any, b: Any) -> list[Any]:
    """Await two coroutines concurrently; if one fails, cancel the other and raise."""
    ta, tb = asyncio.ensure_future(a), asyncio.ensure_future(b)
    try:
        return await asyncio.gather(ta, tb)
    except BaseException:
        for t in (ta, tb):
            t.cancel()
        for t in (ta, tb):
            with contextlib.suppress(BaseException):
                await t
        raise


def _outbox(conn: Any, run_id: int) -> None:
    """Queue the run's full record (the same as GET /api/v1/runs/{id}) for the MES, in the
    transaction that finishes the run, so a finished run is never left undelivered."""
    from station.mes.records import run_record

    payload = run_record(conn, run_id)
    if payload is None:
        raise RuntimeError(f"run {run_id} vanished while it was being finished")
    conn.execute(
        "INSERT INTO outbox (run_id, payload, idempotency_key) VALUES (?, ?, ?)",
        (run_id, json.dumps(payload, allow_nan=False),
         f"run-{run_id}-{uuid.uuid4().hex}"),
    )


def _nearest(current: float, target: float) -> float:
    return target + 360.0 * round((current - target) / 360.0)


def _jsonable(x: Any) -> Any:
    """Numpy scalars/arrays and NaN made JSON-safe (NaN -> None)."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        return _jsonable(x.item())
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x
