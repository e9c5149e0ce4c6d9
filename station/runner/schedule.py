"""The schedule of a run: in which order the sequences go and which windows they share.

Pure: a profile's sequences and timing in, a `Schedule` out, no I/O.

Time model (all on the IMU clock, seconds):

- a fixture move of d degrees at rate v, acceleration a takes d/v + v/a when it reaches
  the rate (d >= v^2/a), else 2 sqrt(d/a) (triangular); both axes move at once, so a
  move to new start angles takes the longer of the two;
- a sequence on its own: move to the start angles, settle, stillness check, start window,
  rotations one after the other, settle, end window;
- the **naive** schedule runs the sequences in the profile's order and moves each time to
  the start angles exactly as listed (unwinding the turns made so far);
- the **optimised** schedule orders the sequences to minimise the total time, moves to
  the nearest equivalent angles (mod 360 deg), and where a sequence ends in the
  orientation the next starts in, the end window of the first is the start window of the
  next: no move, no settle, no second window.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence as SeqType
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from station.srt.sequences import Sequence, fixture_attitude, fixture_moves

if TYPE_CHECKING:
    from station.config import Profile

_SAME_ATTITUDE_TOL = 1e-9


@dataclass(frozen=True)
class Timing:
    """The profile's timing figures that the schedule depends on."""

    window_s: float
    settle_s: float
    still_s: float  # minimum time of the stillness check
    rate_dps: float
    acc_dps2: float
    travel_rate_dps: float
    travel_acc_dps2: float

    @classmethod
    def from_profile(cls, p: Profile) -> Timing:
        return cls(p.window_s, p.settle_s, p.still_window_s, p.rate_dps, p.acc_dps2,
                   p.travel_rate_dps, p.travel_acc_dps2)


@dataclass(frozen=True)
class PlannedSequence:
    """One sequence in the schedule.

    key: the sequence's key in the run ("s<index in the profile order>"), stable across
    reorderings and resumes. start_inner_deg/start_outer_deg: the absolute fixture angles
    to move to. shares_start_window: its start window is the previous sequence's end window.
    """

    key: str
    sequence: Sequence
    position: int
    start_inner_deg: float
    start_outer_deg: float
    shares_start_window: bool
    duration_s: float = 0.0  # estimated station time of this item (move ... end window)

    @property
    def end_angles(self) -> tuple[float, float]:
        inner, outer = self.start_inner_deg, self.start_outer_deg
        for m in fixture_moves(self.sequence):
            if m.axis == "inner":
                inner += m.delta_deg
            else:
                outer += m.delta_deg
        return inner, outer


@dataclass(frozen=True)
class Schedule:
    items: tuple[PlannedSequence, ...]
    duration_s: float  # this schedule's estimated station time
    naive_duration_s: float  # the naive schedule's, same timing
    shared_windows: int

    @property
    def saving(self) -> float:
        """Fraction of the naive duration saved (0.25 = 25 % shorter)."""
        return 1.0 - self.duration_s / self.naive_duration_s

    def summary(self) -> dict[str, float | int]:
        """What the panel and `calibrate --json` show of it."""
        return {"duration_s": self.duration_s, "naive_duration_s": self.naive_duration_s,
                "shared_windows": self.shared_windows}

    def describe(self) -> str:
        return (f"{len(self.items)} sequences, {self.shared_windows} shared windows: "
                f"{self.duration_s:.0f} s against {self.naive_duration_s:.0f} s naive "
                f"({self.saving * 100:.0f} % shorter)")


def move_time(delta_deg: float, rate_dps: float, acc_dps2: float) -> float:
    """Time of a trapezoidal (or triangular) move of |delta_deg| degrees."""
    d = abs(delta_deg)
    if d == 0.0:
        return 0.0
    if d >= rate_dps * rate_dps / acc_dps2:
        return d / rate_dps + rate_dps / acc_dps2
    return 2.0 * math.sqrt(d / acc_dps2)


def rotation_time(seq: Sequence, timing: Timing) -> float:
    return sum(move_time(r.angle_deg, timing.rate_dps, timing.acc_dps2) for r in seq.rotations)


def same_attitude(a: tuple[float, float], b: tuple[float, float]) -> bool:
    """Whether fixture angles a and b (inner, outer) put the IMU in the same attitude."""
    return _same_attitude(*(round(math.fmod(v, 360.0) % 360.0, 9) for v in (*a, *b)))


@functools.lru_cache(maxsize=4096)
def _same_attitude(ai: float, ao: float, bi: float, bo: float) -> bool:
    return bool(np.allclose(fixture_attitude(ai, ao), fixture_attitude(bi, bo),
                            atol=_SAME_ATTITUDE_TOL, rtol=0.0))


def _wrap(delta: float) -> float:
    """delta reduced to (-180, 180]."""
    w = math.fmod(delta, 360.0)
    if w > 180.0:
        w -= 360.0
    elif w <= -180.0:
        w += 360.0
    return w


def nearest_equivalent(current: float, target: float) -> float:
    """The angle equivalent to `target` (mod 360) nearest to `current`."""
    return current + _wrap(target - current)


def _travel(frm: tuple[float, float], to: tuple[float, float], t: Timing) -> float:
    return max(move_time(to[0] - frm[0], t.travel_rate_dps, t.travel_acc_dps2),
               move_time(to[1] - frm[1], t.travel_rate_dps, t.travel_acc_dps2))


def _evaluate(order: SeqType[int], seqs: SeqType[Sequence], timing: Timing, *,
              wrap: bool, share: bool, home: tuple[float, float]) -> tuple[float, list]:
    """Duration of running `order`, and the planned (index, start angles, shared) items."""
    pos = home
    total = 0.0
    plan = []
    prev_end: tuple[float, float] | None = None
    for i in order:
        before = total
        s = seqs[i]
        rot_t, end_delta = _sequence_figures(s, timing)
        start = (s.inner_deg, s.outer_deg)
        shared = bool(share and prev_end is not None and same_attitude(prev_end, start))
        if shared:
            target = pos
        else:
            target = ((nearest_equivalent(pos[0], start[0]), nearest_equivalent(pos[1], start[1]))
                      if wrap else start)
            total += _travel(pos, target, timing) + timing.settle_s + timing.still_s
            total += timing.window_s
        total += rot_t + timing.settle_s + timing.window_s
        plan.append((i, target, shared, total - before))
        end = (target[0] + end_delta[0], target[1] + end_delta[1])
        pos = prev_end = end
    return total, plan


@functools.lru_cache(maxsize=1024)
def _sequence_figures(s: Sequence, timing: Timing) -> tuple[float, tuple[float, float]]:
    """Rotation time and the (inner, outer) change from start to end of a sequence."""
    end = s.end_angles()
    return rotation_time(s, timing), (end[0] - s.inner_deg, end[1] - s.outer_deg)


def naive_duration(seqs: SeqType[Sequence], timing: Timing,
                   home: tuple[float, float] = (0.0, 0.0)) -> float:
    return _evaluate(range(len(seqs)), seqs, timing, wrap=False, share=False, home=home)[0]


def plan(seqs: SeqType[Sequence], timing: Timing, *, optimise: bool = True,
         home: tuple[float, float] = (0.0, 0.0)) -> Schedule:
    """The schedule of `seqs` (in profile order, keys s0, s1, ...)."""
    n = len(seqs)
    if n == 0:
        raise ValueError("a schedule needs at least one sequence")
    naive = naive_duration(seqs, timing, home)
    if optimise:
        order = _optimise(seqs, timing, home)
        total, items = _evaluate(order, seqs, timing, wrap=True, share=True, home=home)
    else:
        total, items = _evaluate(range(n), seqs, timing, wrap=False, share=False, home=home)
    planned = tuple(
        PlannedSequence(f"s{i}", seqs[i], pos, target[0], target[1], shared, item_s)
        for pos, (i, target, shared, item_s) in enumerate(items)
    )
    return Schedule(planned, total, naive, sum(1 for p in planned if p.shares_start_window))


def _optimise(seqs: SeqType[Sequence], timing: Timing, home: tuple[float, float]) -> list[int]:
    """Greedy nearest-neighbour orders from every start, improved by moving single
    sequences and reversing runs (or-opt / 2-opt) until nothing gets shorter."""
    n = len(seqs)

    def cost(order: SeqType[int]) -> float:
        return _evaluate(order, seqs, timing, wrap=True, share=True, home=home)[0]

    best: list[int] = list(range(n))
    best_cost = cost(best)
    for first in range(n):
        order = [first]
        left = [i for i in range(n) if i != first]
        while left:
            nxt = min(left, key=lambda j: (cost([*order, j]), j))
            order.append(nxt)
            left.remove(nxt)
        c = cost(order)
        if c < best_cost - 1e-9:
            best, best_cost = order, c
    improved = True
    while improved:
        improved = False
        for i in range(n):
            for j in range(n):
                if i == j:
                    continue
                cand = best.copy()
                cand.insert(j, cand.pop(i))
                c = cost(cand)
                if c < best_cost - 1e-9:
                    best, best_cost, improved = cand, c, True
        for i in range(n - 1):
            for j in range(i + 2, n + 1):
                cand = best[:i] + best[i:j][::-1] + best[j:]
                c = cost(cand)
                if c < best_cost - 1e-9:
                    best, best_cost, improved = cand, c, True
    return best
