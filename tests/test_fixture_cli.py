"""`srt-station sim fixture` and `srt-station fixture ...` as separate processes on loopback."""

from __future__ import annotations

import json
import re
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.timeout(90)

# The installed entry point (not `python -m station.cli`, where CommandError would be
# __main__.CommandError and escape as a traceback).
CLI = [str(Path(sys.executable).parent / "srt-station")]
SPEED = 50
# The watchdog counts fixture time: at SPEED 50 the default 0.25 s heartbeat period is
# 12.5 s of fixture time, so allow 50 s.
HB = ["--heartbeat-timeout-ms", "50000"]


@pytest.fixture(scope="module")
def sim_port():
    proc = subprocess.Popen(
        [*CLI, "sim", "fixture", "--port", "0", "--speed", str(SPEED), "--inner-deg", "20"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline()
        m = re.search(r"listening on 127\.0\.0\.1:(\d+)", line)
        assert m, f"unexpected first line {line!r}; stderr: {proc.stderr.read()}"
        yield int(m.group(1))
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130  # Ctrl-C is how it is meant to stop


def fixture_cmd(port: int, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*CLI, "fixture", *args, "--port", str(port)],
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_status_home_move_as_json(sim_port):
    r = fixture_cmd(sim_port, "status", "--json")
    assert r.returncode == 0, r.stderr
    st = json.loads(r.stdout)
    assert st["inner"]["act_pos_deg"] == pytest.approx(20.0)
    assert not st["inner"]["homed"] and st["device_id"] == 0x5352

    r = fixture_cmd(sim_port, "home", "--json", *HB)
    assert r.returncode == 0, r.stderr
    st = json.loads(r.stdout)
    assert st["inner"]["homed"] and st["outer"]["homed"]
    assert abs(st["inner"]["act_pos_deg"]) < 0.01

    r = fixture_cmd(sim_port, "move", "--axis", "outer", "--deg", "90", "--vel", "60", "--json",
                    *HB)
    assert r.returncode == 0, r.stderr
    st = json.loads(r.stdout)
    assert abs(st["outer"]["act_pos_deg"] - 90.0) < 0.01 and st["outer"]["in_position"]

    r = fixture_cmd(sim_port, "move", "--axis", "outer", "--deg", "-45", "--relative", *HB)
    assert r.returncode == 0, r.stderr
    assert re.search(r"outer\s+45\.0000\s+0\.000", r.stdout), r.stdout
    assert "IN_POSITION HOMED" in r.stdout and "e-stop released" in r.stdout

    r = fixture_cmd(sim_port, "stop")
    assert r.returncode == 0, r.stderr


def test_user_errors_are_one_line(sim_port):
    r = fixture_cmd(sim_port, "move", "--axis", "inner")
    assert r.returncode == 2
    assert r.stderr.strip() == "srt-station fixture: move needs --axis inner|outer and --deg X"

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        dead = s.getsockname()[1]
    r = fixture_cmd(dead, "status")
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot reach the fixture controller" in lines[0], r.stderr


def test_sim_refuses_a_bad_speed():
    r = subprocess.run(
        [*CLI, "sim", "fixture", "--port", "0", "--speed", "0"],
        capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    assert r.returncode == 2 and "--speed must be > 0" in r.stderr
