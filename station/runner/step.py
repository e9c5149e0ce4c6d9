"""The sequences of one pass: schedule, then each attempt (move, wait still, measure, check).

The pass turns the units of every slot of the fixture run with one motion program: the
fixture's moves and turns are made once, and every wait on the data (the unit at rest,
the turn seen in its data, a window complete) is made per unit on its own IMU clock, all
units at once. Per attempt (tile states): pending -> moving -> settling -> averaging ->
rotating -> settling -> averaging -> done, or repeated / failed. A unit whose attempt's
data fail a check (gap in the IMU counter or CRC errors, bad IMU status, motion in a
window) has the sequence repeated, up to the profile's `max_attempts`, then its run
FAILs with the reason; units whose attempt was good keep it and wait. A fixture fault
that a reset clears fails the attempt of every unit in it. A unit whose IMU is lost is
dropped (its run ABORTED) and the others go on; an e-stop, a fixture fault that is not
cleared and the operator's abort stop all (raised to the fixture run).
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Awaitable, Callable
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from station.config import Profile
from station.fixture.interface import Fixture, FixtureStatus
from station.runner.capture import Capture
from station.runner.checks import stillness
from station.runner.context import RunContext
from station.runner.faults import RunAborted, RunFailed, SequenceFailed
from station.runner.jsonable import jsonable
from station.runner.schedule import PlannedSequence, Timing, move_time, plan
from station.srt.pipeline import SequenceData, measure_sequence
from station.srt.sequences import Sequence, fixture_moves
from station.states import Phase, RunState, SequenceStatus, TileState
from station.store import raw as raw_store
from station.store import runs as runs_store

if TYPE_CHECKING:
    from station.runner.unit import UnitRun

T = TypeVar("T")
Guard = Callable[[Awaitable[Any]], Awaitable[Any]]
#: What one attempt hands to the next when they share a window: the capture, the end
#: window's sample indices and its times.
Shared = tuple[Capture, tuple[int, int], tuple[float, float]]
#: A unit's end: (unit, the RunAborted or the failure reason) -> stored and shown.
DropFn = Callable[["UnitRun", BaseException], Awaitable[None]]


class SequencePass:
    def __init__(self, profile: Profile, fixture: Fixture, guard: Guard, drop: DropFn, *,
                 fixture_timeout_s: float) -> None:
        self.profile = profile
        self.fixture = fixture
        self.guard = guard
        self.drop = drop
        self.fixture_timeout_s = fixture_timeout_s

    # -- what every unit sees -----------------------------------------------------------

    @staticmethod
    def _progress(units: list[UnitRun], step: str) -> None:
        for u in units:
            u.live.progress(step, u.duration_s)

    @staticmethod
    def emit(units: list[UnitRun], kind: str, message: str, **data: Any) -> None:
        for u in units:
            u.live.emit(kind, message, **data)

    async def each(self, units: list[UnitRun],
                   fn: Callable[[UnitRun], Awaitable[T]]) -> dict[UnitRun, T | SequenceFailed]:
        """`fn(u)` for every unit at once: a unit's value, or the SequenceFailed of its
        attempt. A unit whose IMU is lost is dropped (its run ends ABORTED) and left out;
        anything else that stops a run (e-stop, operator's abort) stops all."""
        async def one(u: UnitRun) -> Any:
            try:
                return await fn(u)
            except SequenceFailed as e:
                return e
            except RunAborted as e:
                if e.by != "imu":
                    raise
                await self.drop(u, e)
                return _DROPPED

        values = await _all([one(u) for u in units])
        return {u: v for u, v in zip(units, values, strict=True) if v is not _DROPPED}

    # -- the pass -----------------------------------------------------------------------

    async def run(self, phase: Phase, units: list[UnitRun], todo: dict[UnitRun, set[str]]
                  ) -> None:
        """Schedule the sequences some unit lacks (`todo`: unit -> keys) once, and run
        each for the units that lack it."""
        p = self.profile
        keys = p.sequence_keys()
        wanted = set().union(*todo.values()) if todo else set()
        chosen = [(k, s) for k, s in zip(keys, p.sequences, strict=True) if k in wanted]
        if not chosen:
            return
        st = await self.guard(self.fixture.status())
        home = (st.inner.act_pos_deg, st.outer.act_pos_deg)
        sched = plan([s for _, s in chosen], Timing.from_profile(p),
                     optimise=p.optimise_schedule, home=home)
        for u in units:
            live = u.live
            if phase == Phase.CALIBRATION:
                live.schedule = sched
                live.emit("state", "schedule: " + sched.describe(), state=live.state,
                          duration_s=sched.duration_s, naive_duration_s=sched.naive_duration_s)
                live.set_state(RunState.SEQUENCES, f"{len(todo[u])} sequences to run ({phase})")
            else:
                live.set_state(RunState.VERIFICATION,
                               f"{len(todo[u])} sequences to run ({phase})")
            live.time_left_s = sched.duration_s
        # PlannedSequence keys are s<i> of `chosen`; map them to the run's keys.
        real_key = {f"s{i}": k for i, (k, _) in enumerate(chosen)}
        prev: dict[UnitRun, Shared] = {}
        for item in sched.items:
            key = real_key[item.key]
            need = [u for u in units if u.active and key in todo[u]]
            prev = await self._sequence(phase, key, item, need, prev) if need else {}
            for u in units:
                u.live.time_left_s = max(0.0, u.live.time_left_s - item.duration_s)

    async def _sequence(self, phase: Phase, key: str, item: PlannedSequence,
                        units: list[UnitRun], prev: dict[UnitRun, Shared]
                        ) -> dict[UnitRun, Shared]:
        """One sequence for `units`, repeated for the units whose attempt failed until
        each has a good one or has run out of attempts (its run FAILs)."""
        p = self.profile
        tile = phase == Phase.CALIBRATION
        attempts = {u: runs_store.attempts_so_far(u.db, u.run_id, phase, key) for u in units}
        last_reason: dict[UnitRun, str] = {}
        good: dict[UnitRun, Shared] = {}
        need, rounds = list(units), 0
        while need:
            for u in [u for u in need if attempts[u] + 1 > p.max_attempts]:
                need.remove(u)
                if tile:
                    u.live.tile(key, TileState.FAILED, attempt=attempts[u],
                                reason=last_reason.get(u, ""))
                await self.drop(u, RunFailed(
                    f"sequence {item.sequence.id} ({key}) failed {p.max_attempts} times; "
                    f"last: {last_reason.get(u, '')}"))
            if not need:
                break
            # The start window is shared only on a first attempt that follows a sequence
            # every unit passed at once: after a repeat the fixture went elsewhere.
            share = (prev if rounds == 0 and item.shares_start_window
                     and all(u in prev for u in need) else None)
            results = await self.attempt(phase, key, item,
                                         {u: attempts[u] + 1 for u in need}, share)
            rounds += 1
            retry = []
            for u in need:
                if u not in results:  # dropped (IMU lost)
                    continue
                attempts[u] += 1
                r = results[u]
                if isinstance(r, SequenceFailed):
                    last_reason[u] = str(r)
                    retry.append(u)
                    u.live.emit("fault", f"sequence {item.sequence.id} ({key}) attempt "
                                f"{attempts[u]} failed: {r}; repeating", level="warning")
                    if tile:
                        u.live.tile(key, TileState.REPEATED, attempt=attempts[u],
                                    reason=str(r))
                else:
                    good[u] = r
            need = [u for u in retry if u.active]
            if need:
                await self.recover_fixture(need)
        return good if rounds == 1 else {}

    async def recover_fixture(self, units: list[UnitRun]) -> None:
        """After a failed attempt: stop, reset, enable again (an e-stop aborts instead)."""
        await self.guard(self.fixture.stop())
        await self.guard(self.fixture.fault_reset())
        await self.guard(self.fixture.enable())
        self.emit(units, "fixture", "fixture fault reset and drives enabled")

    # -- one attempt --------------------------------------------------------------------

    async def attempt(self, phase: Phase, key: str, item: PlannedSequence,
                      attempts: dict[UnitRun, int], share: dict[UnitRun, Shared] | None
                      ) -> dict[UnitRun, Shared | SequenceFailed]:
        """Move, wait still, average, rotate, settle, average, check, for every unit of
        `attempts` (unit -> its attempt number); store each unit's result."""
        a = _Attempt(self, phase, key, item, attempts, share is not None)
        await a.open()
        try:
            if share is not None:
                a.share_start_window(share)
            else:
                await a.move()
                await a.start_window()
            await a.rotate()
            await a.end_window()
        except SequenceFailed as e:  # a fixture fault: the attempt failed for every unit
            a.fail_going(e)
        except BaseException as e:
            a.abandon(e)
            raise
        return await a.close()

    # -- motion -------------------------------------------------------------------------

    async def _rotate(self, units: list[UnitRun], seq: Sequence
                      ) -> dict[UnitRun, SequenceFailed | None]:
        """The sequence's rotations, then until each unit's IMU data show the whole turn."""
        p = self.profile
        # Rotations follow one another as soon as the fixture reports each done; the
        # IMU data must then show the whole turn before the end window is looked for
        # (the data arrive later than the fixture's status, on another link).
        first = {u: _rec(u).end_index for u in units}
        total_deg = total_s = 0.0
        for m in fixture_moves(seq):
            self.emit(units, "fixture", f"rotate {m.axis} by {m.delta_deg:+g} deg at "
                      f"{p.rate_dps:g} deg/s", axis=m.axis, delta_deg=m.delta_deg)
            await self.guard(self.fixture.move_relative(m.axis, m.delta_deg, p.rate_dps,
                                                        p.acc_dps2))
            mt = move_time(m.delta_deg, p.rate_dps, p.acc_dps2)
            total_deg += abs(m.delta_deg)
            total_s += mt
            st = await self.guard(self.fixture.wait_in_position(
                m.axis, self.fixture_timeout_s + 3 * mt))
            _fixture_status(units, st)
        return await self.each(units, lambda u: self._wait_motion_seen(
            u, first[u], total_deg, total_s))

    async def _wait_still(self, u: UnitRun, what: str) -> int:
        """Settle, then wait for a still block of data; returns the first index after it."""
        ctx, p, rec = _ctx(u), self.profile, _rec(u)
        i = rec.end_index + ctx.samples(p.settle_s)
        await self.guard(rec.wait_for_index(i))
        still_n = ctx.samples(p.still_window_s)
        give_up = i + ctx.samples(p.still_timeout_s)
        while True:
            await self.guard(rec.wait_for_index(i + still_n))
            t, g, v, missing = rec.recent(i, i + still_n)
            s = stillness(t, g, v, max_rate_dps=p.still_gyro_dps,
                          max_accel_std_mps2=p.still_accel_mps2)
            if s.still and missing == 0:
                return i + still_n
            if i + still_n >= give_up:
                raise SequenceFailed(f"the unit did not come to rest {what} within "
                                     f"{p.still_timeout_s:g} s ({s.describe()})")
            i += still_n

    async def _move_to(self, units: list[UnitRun], inner_deg: float, outer_deg: float
                       ) -> dict[UnitRun, SequenceFailed | None]:
        """Both axes to the nearest equivalent of the angles; then until each unit's data
        show the turn (a unit whose data do not fails its attempt)."""
        p, f = self.profile, self.fixture
        st = await self.guard(f.status())
        frm = (st.inner.act_pos_deg, st.outer.act_pos_deg)
        inner, outer = _nearest(frm[0], inner_deg), _nearest(frm[1], outer_deg)
        first = {u: _rec(u).end_index for u in units}
        self.emit(units, "fixture", f"move to inner {inner:g}, outer {outer:g} deg",
                  inner_deg=inner, outer_deg=outer)
        await self.guard(f.move_absolute("inner", inner, p.travel_rate_dps, p.travel_acc_dps2))
        await self.guard(f.move_absolute("outer", outer, p.travel_rate_dps, p.travel_acc_dps2))
        # The axes turn about perpendicular axes at once: the IMU turns at least by the
        # larger of the two moves.
        angle = max(abs(inner - frm[0]), abs(outer - frm[1]))
        t = max(move_time(inner - frm[0], p.travel_rate_dps, p.travel_acc_dps2),
                move_time(outer - frm[1], p.travel_rate_dps, p.travel_acc_dps2))
        st = await self.guard(f.wait_in_position("both", self.fixture_timeout_s))
        _fixture_status(units, st)
        return await self.each(units, lambda u: self._wait_motion_seen(u, first[u], angle, t))

    async def _wait_motion_seen(self, u: UnitRun, i_from: int, angle_deg: float,
                                move_s: float) -> None:
        """Wait until the unit's IMU data from sample `i_from` show the fixture's turn by
        (about) `angle_deg`: the fixture's "in position" and the IMU samples travel on
        different links with different delays, and windows must come after the motion
        *in the data*, on the IMU clock.

        The budget is counted in samples, in two parts: from `i_from` (the data when the
        move was commanded) for the turn to begin in the data, and from the first turning
        sample for it to end. A stream that lags the fixture (a reader behind, a buffering
        link) only delays the turn in the data; it fails nothing while the data show the
        turn in progress, and a give-up says which part ran out."""
        if angle_deg < 1.0:
            return
        ctx, rec, p = _ctx(u), _rec(u), self.profile
        need = angle_deg * 0.95 - 0.5
        # Turning: a tenth of the move's mean rate (rest, noise and earth rate are far less).
        turning_dps = 0.1 * angle_deg / max(move_s, 0.1)
        turn_s = 3.0 * move_s + p.still_timeout_s  # data allowed once the turn began
        limit = i_from + ctx.samples(turn_s + 120.0)
        step = ctx.samples(0.05)
        seen, i, began, rate_dps = 0.0, i_from, None, 0.0
        while seen < need:
            if i >= limit:
                raise SequenceFailed(_motion_not_seen(ctx.sample_rate_hz, i_from, i, began,
                                                      seen, angle_deg, rate_dps >= turning_dps))
            await self.guard(rec.wait_for_index(min(i + step, limit)))
            j = min(rec.end_index, limit)
            _, g, _, _ = rec.recent(i, j)
            deg = np.degrees(np.linalg.norm(g, axis=1))
            # In steps of 50 ms however much arrived at once (a late stream comes in
            # bursts), so where the turn begins is found to a step.
            for a in range(0, len(deg), step):
                chunk = deg[a:a + step]
                rate_dps = float(chunk.sum()) * ctx.sample_rate_hz / len(chunk)
                if began is None and rate_dps >= turning_dps:
                    began = i + a
                    limit = max(limit, began + ctx.samples(turn_s))
            seen += float(deg.sum())
            i = j


def _motion_not_seen(rate_hz: float, i_from: int, i: int, began: int | None, seen: float,
                     angle_deg: float, turning: bool) -> str:
    """Why the turn was not seen in the data, from what the data show."""
    head = (f"the fixture reported the move done, but the IMU saw only {seen:.1f} of "
            f"{angle_deg:.1f} deg of turn in samples {i_from}..{i}")
    if began is None:
        return (f"{head}: no turn in the {(i - i_from) / rate_hz:.0f} s of data after the "
                "move was commanded, so the IMU stream is behind the fixture by more than "
                "that (a reader or link too slow), or this IMU is not on this slot's table "
                "(check which port it is on)")
    lag = f"the turn began in the data {(began - i_from) / rate_hz:.1f} s after the command"
    if turning:
        return (f"{head} ({lag}), still turning {(i - began) / rate_hz:.0f} s later: the "
                "table turns slower than commanded, or the IMU's gyro reads a rate at rest")
    return f"{head} ({lag}, then it stopped): check the unit is fixed to the table"


_DROPPED = object()


class _Attempt:
    """One attempt at one sequence for the units of a pass: their sequence rows, captures
    and start windows, and each unit's result once it has one (`out`: its Shared, or the
    SequenceFailed that ends its attempt). The phases run in order; a unit with a result
    takes no further part ("going" are the others still active)."""

    def __init__(self, steps: SequencePass, phase: Phase, key: str, item: PlannedSequence,
                 attempts: dict[UnitRun, int], shared: bool) -> None:
        self.steps = steps
        self.phase = phase
        self.key = key
        self.seq = item.sequence
        self.item = item
        self.attempts = attempts
        self.shared = shared
        self.units = list(attempts)
        self.tiles = phase == Phase.CALIBRATION
        self.rows: dict[UnitRun, int] = {}
        self.captures: dict[UnitRun, Capture] = {}
        self.starts: dict[UnitRun, tuple[int, int]] = {}
        self.out: dict[UnitRun, Shared | SequenceFailed] = {}

    # -- the units' state -----------------------------------------------------------------

    def going(self) -> list[UnitRun]:
        return [u for u in self.units if u.active and u not in self.out]

    def tile(self, u: UnitRun, state: TileState, **extra: Any) -> None:
        if self.tiles:
            u.live.tile(self.key, state, **extra)

    def set_tile(self, state: TileState) -> None:
        for u in self.going():
            self.tile(u, state)

    def keep_failures(self, results: dict[UnitRun, Any]) -> None:
        for u in self.units:
            if isinstance(results.get(u), SequenceFailed):
                self.out[u] = results[u]

    def fail_going(self, e: SequenceFailed) -> None:
        for u in self.going():
            self.out[u] = e

    # -- the phases -----------------------------------------------------------------------

    async def open(self) -> None:
        """Each unit's sequence row, written before anything moves."""
        p, seq = self.steps.profile, self.seq
        spec = {**seq.as_dict(), "rate_dps": p.rate_dps, "shared_start_window": self.shared}
        for u in self.units:
            ctx = _ctx(u)
            self.rows[u] = await u.store.write(lambda conn, ctx=ctx, a=self.attempts[u]:
                                               runs_store.start_sequence(
                conn, ctx.run_id, phase=self.phase, seq_key=self.key, seq_id=seq.id,
                position=self.item.position, attempt=a, spec=spec))

    def share_start_window(self, share: dict[UnitRun, Shared]) -> None:
        """The previous sequence's end window is this one's start window."""
        for u in self.units:
            _, (w0, w1), _ = share[u]
            self.captures[u] = _rec(u).begin(self.phase, self.key, self.attempts[u], w0)
            self.starts[u] = (w0, w1)
        self.steps._progress(self.units, f"sequence {self.seq.id}: start window shared with "
                             "the previous one")

    async def move(self) -> None:
        seq = self.seq
        for u in self.units:
            self.tile(u, TileState.MOVING, attempt=self.attempts[u])
        self.steps._progress(self.units, f"sequence {seq.id}: moving to inner "
                             f"{seq.inner_deg:g}, outer {seq.outer_deg:g} deg")
        self.keep_failures(await self.steps._move_to(self.units, seq.inner_deg, seq.outer_deg))

    async def start_window(self) -> None:
        self.set_tile(TileState.SETTLING)
        self.steps._progress(self.units, f"sequence {self.seq.id}: averaging the start window")
        got = await self.steps.each(self.going(), self._start_window)
        self.keep_failures(got)
        self.starts.update({u: v for u, v in got.items() if not isinstance(v, BaseException)})

    async def _start_window(self, u: UnitRun) -> tuple[int, int]:
        steps = self.steps
        w0 = await steps._wait_still(u, "before the start window")
        self.captures[u] = _rec(u).begin(self.phase, self.key, self.attempts[u], w0)
        self.tile(u, TileState.AVERAGING)
        await steps.guard(_rec(u).wait_for_index(w0 + _ctx(u).samples(steps.profile.window_s)))
        return w0, w0 + _ctx(u).samples(steps.profile.window_s)

    async def rotate(self) -> None:
        if not self.going():
            return
        self.set_tile(TileState.ROTATING)
        self.steps._progress(self.going(), f"sequence {self.seq.id}: rotating "
                             f"{self.seq.describe()}")
        self.keep_failures(await self.steps._rotate(self.going(), self.seq))

    async def end_window(self) -> None:
        if not self.going():
            return
        self.set_tile(TileState.SETTLING)
        self.steps._progress(self.going(), f"sequence {self.seq.id}: averaging the end window")
        self.out.update(await self.steps.each(self.going(), self._end_window))

    async def _end_window(self, u: UnitRun) -> Shared:
        """Wait still, average, then check and measure the unit's data and store them."""
        steps, seq, key = self.steps, self.seq, self.key
        e0 = await steps._wait_still(u, "after the rotations")
        self.tile(u, TileState.AVERAGING)
        e1 = e0 + _ctx(u).samples(steps.profile.window_s)
        await steps.guard(_rec(u).wait_for_index(e1))
        c = self.captures[u]
        _rec(u).end(c, e1)
        m, quality, windows = measure_capture(_ctx(u), c, seq, self.starts[u], (e0, e1))
        duration = u.duration_s
        row = self.rows[u]
        stored = sum(b.n for b in c.blocks)
        run_id, phase, attempt = _ctx(u).run_id, self.phase, self.attempts[u]

        def ok(conn: Any) -> None:
            # Complete only in the transaction that finds all its raw data stored.
            raw_store.require_stored(conn, run_id, phase, key, attempt, e1, stored)
            runs_store.end_sequence(conn, row, status=SequenceStatus.OK, windows=windows,
                                    measurements=m, quality=quality)
            runs_store.update_duration(conn, run_id, duration)

        await steps.guard(u.store.write(ok))
        self.tile(u, TileState.DONE, attempt=self.attempts[u])
        u.live.emit("sequence", f"sequence {seq.id} ({key}) done, attempt "
                    f"{self.attempts[u]}", key=key, attempt=self.attempts[u], phase=self.phase)
        return c, (e0, e1), (windows[2], windows[3])

    # -- endings --------------------------------------------------------------------------

    def abandon(self, e: BaseException) -> None:
        """The attempt stops for all (abort, e-stop, station stop): captures discarded, the
        rows ended FAILED with why."""
        stopped = f"stopped: {e}"
        for u in self.units:
            if u in self.captures:
                _rec(u).discard(self.captures[u])
            # Queued, not awaited: the task may be cancelled (abort, station stop).
            with contextlib.suppress(Exception):
                u.store.write_later(lambda conn, rid=self.rows[u]: runs_store.end_sequence(
                    conn, rid, status=SequenceStatus.FAILED, failure_reason=stopped))

    async def close(self) -> dict[UnitRun, Shared | SequenceFailed]:
        """Discard the captures of failed (and dropped) units, end their rows FAILED with
        the reason; each active unit's result."""
        for u in self.units:
            r = self.out.get(u)
            if (not u.active or isinstance(r, SequenceFailed)) and u in self.captures:
                _rec(u).discard(self.captures[u])
            if u.active and isinstance(r, SequenceFailed):
                reason = str(r)
                await u.store.write(lambda conn, rid=self.rows[u], reason=reason:
                                    runs_store.end_sequence(
                    conn, rid, status=SequenceStatus.FAILED, failure_reason=reason))
        return {u: r for u, r in self.out.items() if u.active}


def _ctx(u: UnitRun) -> RunContext:
    assert u.ctx is not None
    return u.ctx


def _rec(u: UnitRun) -> Any:
    assert u.recorder is not None
    return u.recorder


def _fixture_status(units: list[UnitRun], st: FixtureStatus) -> None:
    for u in units:
        u.live.fixture_angles = {"inner": st.inner.act_pos_deg, "outer": st.outer.act_pos_deg}


def measure_capture(ctx: RunContext, c: Capture, seq: Sequence, w: tuple[int, int],
                    e: tuple[int, int]) -> tuple[dict, dict, tuple[float, float, float, float]]:
    """Check one unit's captured attempt and measure it (eq. [1], docs/srt-math.md):
    (measurements, quality, windows (start t0, t1, end t0, t1) in s on the IMU clock)."""
    p = ctx.profile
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
    dt = 1.0 / ctx.sample_rate_hz
    windows = (float(t[0] - dt), float(t[w[1] - 1 - w[0]]),
               float(t[e[0] - w[0]] - dt), float(t[-1]))
    data = SequenceData("m", seq, t, dth, dv, (windows[0], windows[1]),
                        (windows[2], windows[3]), p.rate_dps)
    m = measure_sequence(data, ctx.site, ctx.options)
    md = jsonable(m.as_dict())
    quality["samples"] = len(t)
    quality["measure"] = jsonable(getattr(m, "quality", {}) or {})
    return md, quality, windows


async def _all(coros: list[Awaitable[Any]]) -> list[Any]:
    """Await coroutines concurrently; if one fails, cancel the others and raise."""
    tasks = [asyncio.ensure_future(c) for c in coros]
    try:
        return await asyncio.gather(*tasks)
    except BaseException:
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(BaseException):
                await t
        raise


def _nearest(current: float, target: float) -> float:
    return target + 360.0 * round((current - target) / 360.0)
