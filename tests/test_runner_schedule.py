"""The schedule: shorter than the naive one by sharing windows, with the same accuracy."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from station.config import DEFAULT_PROFILE, load_profile
from station.runner.schedule import Timing, move_time, plan, same_attitude
from station.srt.params import GROUP_OF, PARAM_NAMES
from station.srt.sequences import SEQUENCES


def test_move_time_trapezoid_and_triangle() -> None:
    assert move_time(0.0, 30, 60) == 0.0
    assert move_time(360.0, 30, 60) == pytest.approx(360 / 30 + 30 / 60)
    # Too short to reach the rate: accelerate half way, decelerate the other half.
    assert move_time(10.0, 30, 60) == pytest.approx(2 * (10 / 60) ** 0.5)
    assert move_time(-10.0, 30, 60) == move_time(10.0, 30, 60)


def test_same_attitude_modulo_full_turns() -> None:
    assert same_attitude((0.0, 360.0), (0.0, 0.0))
    assert same_attitude((450.0, -90.0), (90.0, 270.0))
    assert not same_attitude((0.0, 180.0), (0.0, 0.0))
    assert not same_attitude((180.0, 180.0), (0.0, 0.0))


def test_default_profile_schedule_is_a_quarter_shorter_and_consistent() -> None:
    p = load_profile()
    s = plan(p.sequences, Timing.from_profile(p))
    assert sorted(i.key for i in s.items) == sorted(f"s{i}" for i in range(17))
    assert s.saving >= 0.25, s.describe()
    assert s.shared_windows == 9
    # A shared window is only planned where the previous sequence ends where this starts.
    prev = None
    for item in s.items:
        if item.shares_start_window:
            assert prev is not None
            assert same_attitude(prev.end_angles, (item.sequence.inner_deg,
                                                   item.sequence.outer_deg))
        prev = item
    naive = plan(p.sequences, Timing.from_profile(p), optimise=False)
    assert naive.duration_s == pytest.approx(s.naive_duration_s)
    assert [i.key for i in naive.items] == [f"s{i}" for i in range(17)]
    assert naive.shared_windows == 0


def test_single_sequence_plans() -> None:
    p = load_profile()
    s = plan([SEQUENCES["7"]], Timing.from_profile(p))
    assert len(s.items) == 1 and not s.items[0].shares_start_window
    with pytest.raises(ValueError):
        plan([], Timing.from_profile(p))


@pytest.mark.slow
@pytest.mark.calibration
@pytest.mark.timeout(300)
def test_optimised_and_naive_runs_reach_the_same_accuracy(tmp_path: Path) -> None:
    naive_profile = tmp_path / "naive.toml"
    naive_profile.write_text(DEFAULT_PROFILE.read_text().replace(
        "optimise_schedule = true", "optimise_schedule = false"))
    results = {}
    for name, extra in (("optimised", []), ("naive", ["--profile", str(naive_profile)])):
        p = subprocess.run(
            [sys.executable, "-m", "station.cli", "calibrate", "--sim", "--rate", "200",
             "--serial", "SCH-1",
             "--seed", "2", "--db", str(tmp_path / f"{name}.db"), "--json", *extra],
            capture_output=True, text=True, timeout=240)
        out = json.loads(p.stdout)
        assert out["outcome"] == "PASS", (name, out["reasons"])
        worst = max(abs(out["errors"][n] - out["truth"]["errors"][n])
                    / GROUP_OF[n].display_scale for n in PARAM_NAMES)
        results[name] = (out["duration_s"], worst, out["schedule"])
    (d_opt, w_opt, s_opt), (d_naive, w_naive, s_naive) = results["optimised"], results["naive"]
    print(f"\nschedule: planned {s_opt['duration_s']:.0f} s vs naive "
          f"{s_opt['naive_duration_s']:.0f} s; station time {d_opt:.0f} s vs "
          f"{d_naive:.0f} s; worst error {w_opt:.2f} vs "
          f"{w_naive:.2f} ppm/urad/ug")
    assert s_opt["duration_s"] <= 0.75 * s_opt["naive_duration_s"]
    assert s_naive["shared_windows"] == 0
    # Measured station time includes waiting for the simulator's data under load, so
    # only the planned durations carry the 25 %; the measured ones must still agree.
    assert d_opt < d_naive
    assert w_opt < 5.0 and w_naive < 5.0


def test_item_durations_add_up_to_the_schedule() -> None:
    p = load_profile()
    for optimise in (True, False):
        s = plan(p.sequences, Timing.from_profile(p), optimise=optimise)
        assert sum(i.duration_s for i in s.items) == pytest.approx(s.duration_s)
        # A sequence that shares its start window costs no move, settle or start window.
        t = Timing.from_profile(p)
        for i in s.items:
            if i.shares_start_window:
                assert i.duration_s == pytest.approx(
                    move_time_total(i.sequence, t) + t.settle_s + t.window_s)


def move_time_total(seq, t: Timing) -> float:
    return sum(move_time(r.angle_deg, t.rate_dps, t.acc_dps2) for r in seq.rotations)
