"""`srt-station sim imu` and `srt-station imu monitor` as real processes over a real pty."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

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
        out = subprocess.run(
            [*STATION, "imu", "monitor", "--port", port, "--codec", "stim300", "--rate", "500",
             "--seconds", "2", "--json"],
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
    assert stats["packets"] > 500 and stats["crc_errors"] == 0 and stats["missing"] == 0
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
