"""The sequences of one pass: schedule, then each attempt (move, wait still, measure, check).

Per attempt (tile states): pending -> moving -> settling -> averaging -> rotating ->
settling -> averaging -> done, or repeated / failed. An attempt whose data fail a check
(gap in the IMU counter or CRC errors, bad IMU status, motion in a window, a fixture
fault that a reset clears) is repeated up to the profile's `max_attempts`, then the run
FAILs with the reason. The motion (fixture moves and waits) and the unit's data path
(`Capture`, `measure_capture`) are kept apart so that one motion program could later
serve several units.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np

from station.fixture.interface import Fixture, FixtureStatus
from station.runner.capture import Capture, Recorder
from station.runner.checks import stillness
from station.runner.context import RunContext
from station.runner.faults import RunFailed, SequenceFailed
from station.runner.live import LiveRun
from station.runner.schedule import PlannedSequence, Timing, move_time, plan
from station.runner.storage import RunStore
from station.srt.pipeline import SequenceData, measure_sequence
from station.srt.sequences import Sequence, fixture_moves
from station.states import Phase, RunState, SequenceStatus, TileState
from station.store import runs as runs_store

Guard = Callable[[Awaitable[Any]], Awaitable[Any]]
#: What one attempt hands to the next when they share a window: the capture, the end
#: window's sample indices and its times.
Shared = tuple[Capture, tuple[int, int], tuple[float, float]]


class SequencePass:
    def __init__(self, ctx: RunContext, fixture: Fixture, recorder: Recorder, store: RunStore,
                 live: LiveRun, guard: Guard, duration_s: Callable[[], float], *,
                 fixture_timeout_s: float) -> None:
        self.ctx = ctx
        self.fixture = fixture
        self.rec = recorder
        self.store = store
        self.live = live
        self.guard = guard
        self.duration_s = duration_s
        self.fixture_timeout_s = fixture_timeout_s

    def _progress(self, step: str) -> None:
        self.live.progress(step, self.duration_s())

    # -- the pass -----------------------------------------------------------------------

    async def run(self, phase: Phase, todo: list[tuple[str, Sequence]]) -> None:
        """Schedule `todo` ((key, sequence) in profile order) and run every attempt."""
        p = self.ctx.profile
        seqs = [s for _, s in todo]
        st = await self.guard(self.fixture.status())
        home = (st.inner.act_pos_deg, st.outer.act_pos_deg)
        sched = plan(seqs, Timing.from_profile(p), optimise=p.optimise_schedule, home=home)
        live = self.live
        if phase == Phase.CALIBRATION:
            live.schedule = sched
            live.emit("state", "schedule: " + sched.describe(), state=live.state,
                      duration_s=sched.duration_s, naive_duration_s=sched.naive_duration_s)
            live.set_state(RunState.SEQUENCES, f"{len(seqs)} sequences to run ({phase})")
        else:
            live.set_state(RunState.VERIFICATION, f"{len(seqs)} sequences to run ({phase})")
        # PlannedSequence keys are s<i> of `todo`; map them to the run's keys.
        real_key = {f"s{i}": k for i, (k, _) in enumerate(todo)}
        live.time_left_s = sched.duration_s
        prev: Shared | None = None
        for item in sched.items:
            key = real_key[item.key]
            prev = await self._sequence(phase, key, item, prev)
            live.time_left_s = max(0.0, live.time_left_s - item.duration_s)

    async def _sequence(self, phase: Phase, key: str, item: PlannedSequence,
                        prev: Shared | None) -> Shared | None:
        """One sequence, repeated until an attempt succeeds or the attempts run out."""
        p = self.ctx.profile
        tile = phase == Phase.CALIBRATION
        attempts = runs_store.attempts_so_far(self.store.db, self.ctx.run_id, phase, key)
        last_reason = ""
        while True:
            attempt = attempts + 1
            if attempt > p.max_attempts:
                if tile:
                    self.live.tile(key, TileState.FAILED, attempt=attempts, reason=last_reason)
                raise RunFailed(f"sequence {item.sequence.id} ({key}) failed {p.max_attempts} "
                                f"times; last: {last_reason}")
            share = prev if (item.shares_start_window and prev is not None) else None
            try:
                return await self.attempt(phase, key, item, attempt, share)
            except SequenceFailed as e:
                last_reason = str(e)
                attempts = attempt
                prev = None
                self.live.emit("fault", f"sequence {item.sequence.id} ({key}) attempt "
                               f"{attempt} failed: {e}; repeating", level="warning")
                if tile:
                    self.live.tile(key, TileState.REPEATED, attempt=attempt, reason=str(e))
                await self.recover_fixture()

    async def recover_fixture(self) -> None:
        """After a fixture fault: stop, reset, enable again (an e-stop aborts instead)."""
        await self.guard(self.fixture.stop())
        await self.guard(self.fixture.fault_reset())
        await self.guard(self.fixture.enable())
        self.live.emit("fixture", "fixture fault reset and drives enabled")

    # -- one attempt --------------------------------------------------------------------

    async def attempt(self, phase: Phase, key: str, item: PlannedSequence, attempt: int,
                      share: Shared | None) -> Shared:
        """Move, wait still, average, rotate, settle, average, check; store the result."""
        ctx, p, rec = self.ctx, self.ctx.profile, self.rec
        seq = item.sequence
        n_win = ctx.samples(p.window_s)
        spec = {**seq.as_dict(), "rate_dps": p.rate_dps, "shared_start_window": share is not None}
        rid = await self.store.write(lambda conn: runs_store.start_sequence(
            conn, ctx.run_id, phase=phase, seq_key=key, seq_id=seq.id,
            position=item.position, attempt=attempt, spec=spec))
        tile = phase == Phase.CALIBRATION
        live = self.live
        capture: Capture | None = None
        try:
            if share is not None:
                _, (w0, w1), _ = share
                capture = rec.begin(phase, key, attempt, w0)
                self._progress(f"sequence {seq.id}: start window shared with the previous one")
            else:
                if tile:
                    live.tile(key, TileState.MOVING, attempt=attempt)
                self._progress(f"sequence {seq.id}: moving to inner {seq.inner_deg:g}, "
                               f"outer {seq.outer_deg:g} deg")
                st = await self.guard(self.fixture.status())
                tgt_i = _nearest(st.inner.act_pos_deg, seq.inner_deg)
                tgt_o = _nearest(st.outer.act_pos_deg, seq.outer_deg)
                await self._move_to(tgt_i, tgt_o, (st.inner.act_pos_deg, st.outer.act_pos_deg))
                if tile:
                    live.tile(key, TileState.SETTLING)
                w0 = await self._wait_still("before the start window")
                capture = rec.begin(phase, key, attempt, w0)
                if tile:
                    live.tile(key, TileState.AVERAGING)
                self._progress(f"sequence {seq.id}: averaging the start window")
                w1 = w0 + n_win
                await self.guard(rec.wait_for_index(w1))
            if tile:
                live.tile(key, TileState.ROTATING, attempt=attempt)
            self._progress(f"sequence {seq.id}: rotating {seq.describe()}")
            await self._rotate(seq)
            if tile:
                live.tile(key, TileState.SETTLING)
            e0 = await self._wait_still("after the rotations")
            if tile:
                live.tile(key, TileState.AVERAGING)
            self._progress(f"sequence {seq.id}: averaging the end window")
            e1 = e0 + n_win
            await self.guard(rec.wait_for_index(e1))
            rec.end(capture, e1)
            measurement, quality, windows = measure_capture(ctx, capture, seq, (w0, w1),
                                                            (e0, e1))
        except SequenceFailed as e:
            if capture is not None:
                rec.discard(capture)
            reason = str(e)
            await self.store.write(lambda conn: runs_store.end_sequence(
                conn, rid, status=SequenceStatus.FAILED, failure_reason=reason))
            raise
        except BaseException as e:
            if capture is not None:
                rec.discard(capture)
            # Queued, not awaited: the task may be cancelled (abort, station stop).
            stopped = f"stopped: {e}"
            with contextlib.suppress(Exception):
                self.store.write_later(lambda conn: runs_store.end_sequence(
                    conn, rid, status=SequenceStatus.FAILED, failure_reason=stopped))
            raise
        duration = self.duration_s()

        def ok(conn: Any) -> None:
            runs_store.end_sequence(conn, rid, status=SequenceStatus.OK, windows=windows,
                                    measurements=measurement, quality=quality)
            runs_store.update_duration(conn, ctx.run_id, duration)

        await self.store.write(ok)
        if tile:
            live.tile(key, TileState.DONE, attempt=attempt)
        live.emit("sequence", f"sequence {seq.id} ({key}) done, attempt {attempt}",
                  key=key, attempt=attempt, phase=phase)
        return capture, (e0, e1), (windows[2], windows[3])

    # -- motion -------------------------------------------------------------------------

    async def _rotate(self, seq: Sequence) -> None:
        """The sequence's rotations, then until the IMU data show the whole turn."""
        p = self.ctx.profile
        # Rotations follow one another as soon as the fixture reports each done; the
        # IMU data must then show the whole turn before the end window is looked for
        # (the data arrive later than the fixture's status, on another link).
        i_first = self.rec.end_index
        total_deg = total_s = 0.0
        for m in fixture_moves(seq):
            self.live.emit("fixture", f"rotate {m.axis} by {m.delta_deg:+g} deg at "
                           f"{p.rate_dps:g} deg/s", axis=m.axis, delta_deg=m.delta_deg)
            await self.guard(self.fixture.move_relative(m.axis, m.delta_deg, p.rate_dps,
                                                        p.acc_dps2))
            mt = move_time(m.delta_deg, p.rate_dps, p.acc_dps2)
            total_deg += abs(m.delta_deg)
            total_s += mt
            st = await self.guard(self.fixture.wait_in_position(
                m.axis, self.fixture_timeout_s + 3 * mt))
            self._fixture_status(st)
        await self._wait_motion_seen(i_first, total_deg, total_s)

    async def _wait_still(self, what: str) -> int:
        """Settle, then wait for a still block of data; returns the first index after it."""
        ctx, p, rec = self.ctx, self.ctx.profile, self.rec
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

    async def _move_to(self, inner: float, outer: float, frm: tuple[float, float]) -> None:
        p = self.ctx.profile
        f = self.fixture
        i_cmd = self.rec.end_index
        self.live.emit("fixture", f"move to inner {inner:g}, outer {outer:g} deg",
                       inner_deg=inner, outer_deg=outer)
        await self.guard(f.move_absolute("inner", inner, p.travel_rate_dps, p.travel_acc_dps2))
        await self.guard(f.move_absolute("outer", outer, p.travel_rate_dps, p.travel_acc_dps2))
        # The axes turn about perpendicular axes at once: the IMU turns at least by the
        # larger of the two moves.
        angle = max(abs(inner - frm[0]), abs(outer - frm[1]))
        t = max(move_time(inner - frm[0], p.travel_rate_dps, p.travel_acc_dps2),
                move_time(outer - frm[1], p.travel_rate_dps, p.travel_acc_dps2))
        st, _ = await _both(self.guard(f.wait_in_position("both", self.fixture_timeout_s)),
                            self._wait_motion_seen(i_cmd, angle, t))
        self._fixture_status(st)

    async def _wait_motion_seen(self, i_from: int, angle_deg: float, move_s: float) -> None:
        """Wait until the IMU data from sample `i_from` show the fixture's turn by (about)
        `angle_deg`: the fixture's "in position" and the IMU samples travel on different
        links with different delays, and windows must come after the motion *in the
        data*, on the IMU clock."""
        if angle_deg < 1.0:
            return
        ctx, rec = self.ctx, self.rec
        need = angle_deg * 0.95 - 0.5
        seen = 0.0
        i = i_from
        limit = i_from + ctx.samples(3.0 * move_s + ctx.profile.still_timeout_s + 120.0)
        step = ctx.samples(0.05)
        while seen < need:
            if i >= limit:
                raise SequenceFailed(
                    f"the fixture reported the move done, but the IMU saw only {seen:.1f} of "
                    f"{angle_deg:.1f} deg of turn in samples {i_from}..{i}: check the unit "
                    "is fixed to the table"
                )
            await self.guard(rec.wait_for_index(min(i + step, limit)))
            j = min(rec.end_index, limit)
            _, g, _, _ = rec.recent(i, j)
            seen += float(np.degrees(np.linalg.norm(g, axis=1).sum()))
            i = j

    def _fixture_status(self, st: FixtureStatus) -> None:
        self.live.fixture_angles = {"inner": st.inner.act_pos_deg, "outer": st.outer.act_pos_deg}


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


async def _both(a: Awaitable[Any], b: Awaitable[Any]) -> list[Any]:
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


def _nearest(current: float, target: float) -> float:
    return target + 360.0 * round((current - target) / 360.0)


def jsonable(x: Any) -> Any:
    """Numpy scalars/arrays and NaN made JSON-safe (NaN -> None)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, np.generic):
        return jsonable(x.item())
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x
