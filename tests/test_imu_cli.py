"""`srt-station sim imu` and `srt-station imu monitor` as real processes over a real pty."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

# The installed entry point (`python -m station.cli` would load a second CommandError).
STATION = [str(Path(sys.executable).parent / "srt-station")]


def test_monitor_json_against_sim_imu(tmp_path: Path) -> None:
    port = str(tmp_path / "imu0")
    sim = subprocess.Popen(
        [*STATION, "sim", "imu", "--port", port, "--codec", "stim300", "--rate", "500",
         "--seconds", "20"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        assert sim.stdout is not None
        first = sim.stdout.readline()
        assert "simulated stim300 IMU" in first and "tactical" in first
        assert port in sim.stdout.readline()
        # The rate is that of the last second: 4 s leave what the simulator queued while
        # the monitor was starting (seconds on a loaded machine) out of it.
        out = subprocess.run(
            [*STATION, "imu", "monitor", "--port", port, "--codec", "stim300", "--rate", "500",
             "--seconds", "4", "--json"],
            capture_output=True, text=True, timeout=30,
        )
    finally:
        sim.terminate()
        sim.wait(10)
    assert out.returncode == 0, out.stderr
    stats = json.loads(out.stdout)
    for key in ("packets", "crc_errors", "missing", "resyncs", "rate_hz", "reconnects"):
        assert key in stats
    # Joining a running device may cut one packet (garbage) but loses nothing after that.
    assert stats["packets"] > 1000 and stats["crc_errors"] == 0 and stats["missing"] == 0
    assert 400 < stats["rate_hz"] < 600
    assert sim.returncode == 0
    assert "sent" in sim.stdout.read()


def test_monitor_on_a_missing_port_fails_in_one_line(tmp_path: Path) -> None:
    port = str(tmp_path / "nothing")
    t0 = time.monotonic()
    out = subprocess.run([*STATION, "imu", "monitor", "--port", port, "--seconds", "0.5",
                          "--json"], capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and out.stdout == ""
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and port in lines[0] and "cannot open IMU port" in lines[0]
    assert "retrying" not in lines[0]
    assert time.monotonic() - t0 < 20


def test_monitor_names_a_stim300_setting_the_data_contradict(tmp_path: Path) -> None:
    # A STIM300 at 500 samples/s with CR LF termination, as its datasheet has it.
    port = str(tmp_path / "stim")
    sim = subprocess.Popen(
        [*STATION, "sim", "imu", "--port", port, "--codec", "stim300", "--rate", "500",
         "--termination", "crlf", "--latency-us", "506", "--seconds", "20"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        assert sim.stdout is not None
        sim.stdout.readline()
        sim.stdout.readline()
        assert "--termination crlf" in sim.stdout.readline()
        monitor = [*STATION, "imu", "monitor", "--port", port, "--codec", "stim300",
                   "--seconds", "1.5", "--json"]
        # The simulator's first second or two can reach no reader on a loaded machine
        # (seen with and without the changes of issue 19): take the good settings again
        # until packets come, then judge the wrong ones.
        for _ in range(4):
            good = subprocess.run([*monitor, "--rate", "500", "--termination", "crlf"],
                                  capture_output=True, text=True, timeout=30)
            if good.returncode == 0:
                break
        wrong_rate = subprocess.run([*monitor, "--rate", "1000", "--termination", "crlf"],
                                    capture_output=True, text=True, timeout=30)
        no_crlf = subprocess.run([*monitor, "--rate", "500"], capture_output=True, text=True,
                                 timeout=30)
    finally:
        sim.terminate()
        sim.wait(10)
    assert good.returncode == 0, good.stderr
    stats = json.loads(good.stdout)
    assert stats["packets"] > 300 and stats["missing"] == 0 and stats["resyncs"] == 0
    assert stats["latency_us"] == 506.0 and stats["config_error"] is None
    # Issue 19: the monitor is the diagnostic for wrong settings: it shows what arrives
    # and names the setting the data contradict as a warning (the calibration refuses).
    for out, words in ((wrong_rate, "the unit outputs 500 samples/s, but sample_rate_hz is 1000"),
                       (no_crlf, "termination = 'crlf'")):
        assert out.returncode == 0, out.stderr
        stats = json.loads(out.stdout)
        assert stats["packets"] > 300 and stats["config_error"] is None
        assert words in stats["config_warning"]
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("srt-station imu: warning:")
        assert words in lines[0]
    # What the wrong rate does to the data is what a technician sees: every other sample
    # of the 1000/s clock missing.
    wrong = json.loads(wrong_rate.stdout)
    assert wrong["missing"] == pytest.approx(wrong["packets"], rel=0.05)
