"""The offline scenario (simulate_run) and the `srt-station simulate` command."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from station.cli import main
from station.recording import load_recording
from station.sim.physics import FixtureImperfections, ScenarioConfig, log_rotation, simulate_run
from station.srt.earth import EARTH_RATE, Site
from station.srt.params import PARAM_NAMES
from station.srt.rotation import exp_so3

# The console script; `python -m station.cli` would define a second CommandError class.
STATION = str(Path(sys.executable).parent / "srt-station")
FAST = {"sample_rate_hz": 200.0, "window_s": 2.0, "settle_s": 0.5, "rate_dps": 60.0,
        "accel_dps2": 120.0}  # fmt: skip


def test_scenario_windows_motion_and_truth():
    errors = {"kxx": 1e-4, "lz": 1e-2, "nxy": -2e-4}
    cfg = ScenarioConfig(
        sequences=("1", "6", "13"), noise=False, errors=errors,
        gyro_bias_radps=(1e-5, 0.0, -1e-5), fixture_error_rad=1e-3, seed=3,
        site=Site(45.0, 100.0, 30.0), **FAST,
    )  # fmt: skip
    rec, truth = simulate_run(cfg)
    assert [s.spec.id for s in rec.sequences] == ["1", "6", "13"]
    assert truth["errors"]["kxx"] == 1e-4 and set(truth["errors"]) == set(PARAM_NAMES)
    assert truth["gyro_bias_radps"] == {"bx": 1e-5, "by": 0.0, "bz": -1e-5}
    assert truth["noise"] is None and truth["seed"] == 3
    assert FixtureImperfections.from_dict(truth["fixture_imperfections"]).mounting_rad.shape == (3,)
    json.dumps(truth)  # serialisable as it is
    dt = 1.0 / FAST["sample_rate_hz"]
    prev_end = -np.inf
    for s in rec.sequences:
        # data start exactly at the start window; windows W long; windows at the data ends
        assert s.t[0] == pytest.approx(s.start_window_s[0] + dt, abs=1e-12)
        assert s.start_window_s[1] - s.start_window_s[0] == pytest.approx(2.0, abs=1e-9)
        assert s.end_window_s[1] == s.t[-1]
        assert s.end_window_s[1] - s.end_window_s[0] == pytest.approx(2.0, abs=1e-9)
        assert s.t[0] > prev_end  # time runs on across sequences
        prev_end = s.t[-1]
        # still in both windows: gyro output is earth rate + bias, far below the turn rate
        for w in (s.start_window_s, s.end_window_s):
            inside = (s.t > w[0]) & (s.t <= w[1])
            rate = np.linalg.norm(s.dtheta[inside], axis=1) / dt
            assert rate.max() < 3 * EARTH_RATE + 2e-5
        # the turns are all there: total turned angle ~ the sequence's total angle
        turned = np.rad2deg(np.sum(np.linalg.norm(s.dtheta, axis=1)))
        assert turned == pytest.approx(s.spec.total_angle_deg, rel=2e-3)


def test_scenario_end_attitude_matches_nominal_sequence():
    cfg = ScenarioConfig(sequences=("6",), noise=False, errors={}, fixture_error_rad=0.0,
                         **FAST)  # fmt: skip
    rec, _ = simulate_run(cfg)
    s = rec.sequences[0]
    c = np.eye(3)
    for d in exp_so3(s.dtheta):
        c = c @ d
    # perfect IMU and fixture: the gyro chain equals the nominal C_BEnd^BStrt up to earth
    # rate over the sequence (w_e * duration)
    duration = s.t[-1] - s.start_window_s[0]
    err = np.linalg.norm(log_rotation(s.spec.c_end_start().T @ c))
    assert err < 1.01 * EARTH_RATE * duration


def test_simulate_command_writes_a_loadable_recording(tmp_path: Path, capsys):
    out, truth = tmp_path / "rec.npz", tmp_path / "truth.json"
    code = main([
        "simulate", "--out", str(out), "--truth-out", str(truth), "--grade", "tactical",
        "--seed", "5", "--sequences", "1,13", "--sample-rate", "200", "--window-s", "2",
        "--settle-s", "0.5", "--rate-dps", "60", "--accel-dps2", "120", "--noise", "on",
        "--latitude", "50", "--heading", "10", "--height", "300", "--gravity", "9.81",
        "--serial", "SN-42", "--json",
    ])  # fmt: skip
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["sequences"] == ["1", "13"] and summary["out"] == str(out)
    rec = load_recording(out)
    assert rec.serial == "SN-42" and rec.sample_rate_hz == 200.0
    assert rec.site == Site(50.0, 300.0, 10.0, 9.81)
    assert [s.spec.id for s in rec.sequences] == ["1", "13"]
    assert summary["samples"] == sum(len(s.t) for s in rec.sequences)
    t = json.loads(truth.read_text())
    assert t["grade"] == "tactical" and t["seed"] == 5 and t["noise"]["bias_corr_time_s"] > 0
    assert set(t["errors"]) == set(PARAM_NAMES)


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--sequences", "1,99"], "unknown sequence id(s) 99"),
        (["--rate-dps", "0"], "rate_dps must be positive"),
        (["--latitude", "100"], "outside -90..90"),
        (["--window-s", "0.05"], "window_s 0.05 is too short"),
    ],
)
def test_simulate_command_bad_options_exit_with_one_line(tmp_path: Path, args, expected):
    proc = subprocess.run(
        [STATION, "simulate", "--out", str(tmp_path / "r.npz"), *args],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0] and "Traceback" not in proc.stderr
    assert not (tmp_path / "r.npz").exists()
