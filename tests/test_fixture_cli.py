"""`srt-station fixture ...` and `srt-station sim fixture` on loopback.

The technician commands run in-process (`station.cli.main`) against a simulated fixture
served from a thread with its own event loop; `sim fixture` runs as a real process once.
"""

from __future__ import annotations

import asyncio
import json
import re
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from station.cli import main
from tests.threaded_fixture import threaded_fixture

pytestmark = pytest.mark.timeout(90)

SPEED = 50
# The watchdog counts fixture time: at SPEED 50 the default 0.25 s heartbeat period is
# 12.5 s of fixture time, so allow 50 s.
HB = ["--heartbeat-timeout-ms", "50000"]


@pytest.fixture(scope="module")
def sim_port():
    with threaded_fixture(speed=SPEED, inner_deg=20.0) as port:
        yield port


def run_cli(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_status_home_move_stop(sim_port, capsys):
    port = ["--port", str(sim_port)]
    code, out, err = run_cli(capsys, "fixture", "status", "--json", *port)
    assert code == 0, err
    st = json.loads(out)
    assert st["inner"]["act_pos_deg"] == pytest.approx(20.0)
    assert not st["inner"]["homed"] and st["device_id"] == 0x5352

    code, out, err = run_cli(capsys, "fixture", "home", "--json", *port, *HB)
    assert code == 0, err
    st = json.loads(out)
    assert st["inner"]["homed"] and st["outer"]["homed"]
    assert abs(st["inner"]["act_pos_deg"]) < 0.01

    code, out, err = run_cli(
        capsys, "fixture", "move", "--axis", "outer", "--deg", "90", "--vel", "60", "--json",
        *port, *HB,
    )  # fmt: skip
    assert code == 0, err
    st = json.loads(out)
    assert abs(st["outer"]["act_pos_deg"] - 90.0) < 0.01 and st["outer"]["in_position"]

    code, out, err = run_cli(
        capsys, "fixture", "move", "--axis", "outer", "--deg", "-45", "--relative", *port, *HB
    )
    assert code == 0, err
    assert re.search(r"outer\s+45\.0000\s+0\.000", out), out
    assert "IN_POSITION HOMED" in out and "e-stop released" in out

    code, out, err = run_cli(capsys, "fixture", "stop", "--json", *port)
    assert code == 0, err
    assert not json.loads(out)["outer"]["moving"]


def test_user_errors_are_one_line(sim_port, capsys):
    code, _, err = run_cli(capsys, "fixture", "move", "--axis", "inner", "--port", str(sim_port))
    assert code == 2
    assert err.strip() == "srt-station fixture: move needs --axis inner|outer and --deg X"

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        dead = s.getsockname()[1]
    code, _, err = run_cli(capsys, "fixture", "status", "--port", str(dead))
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "cannot reach the fixture controller" in lines[0], err

    code, _, err = run_cli(capsys, "fixture", "status", "--port", "0")
    assert code == 2 and "'port' must be 1..65535" in err


def test_sim_fixture_process_serves_until_ctrl_c(capsys):
    # The installed entry point (with `python -m station.cli` CommandError would be
    # __main__.CommandError).
    exe = str(Path(sys.executable).parent / "srt-station")
    proc = subprocess.Popen(
        [exe, "sim", "fixture", "--port", "0", "--speed", "20", "--outer-deg", "-12.5"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        line = proc.stdout.readline()
        m = re.search(r"listening on 127\.0\.0\.1:(\d+) \(Modbus TCP, unit 1, speed 20x\)", line)
        assert m, f"unexpected first line {line!r}"
        assert "heartbeat_timeout_ms >= 20000" in proc.stdout.readline()
        code, out, err = run_cli(capsys, "fixture", "status", "--json", "--port", m.group(1))
        assert code == 0, err
        assert json.loads(out)["outer"]["act_pos_deg"] == pytest.approx(-12.5)
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130  # Ctrl-C is how it is meant to stop

    r = subprocess.run(
        [exe, "sim", "fixture", "--port", "0", "--speed", "0"],
        capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    assert r.returncode == 2 and "--speed must be > 0" in r.stderr


def test_sim_fixture_options_and_rtu(tmp_path):
    # `sim fixture --rtu` on one end of a null-modem pair of ptys, the station's RTU
    # client on the other; the options of real fixtures are announced.
    import os
    import tty

    from station.commands.sim_fixture import parse_exception
    from station.sim.fixture_server import InjectedException

    assert parse_exception("4@t=120") == InjectedException(4, at_time_s=120.0)
    assert parse_exception("6@req=10") == InjectedException(6, at_request=10)
    exe = str(Path(sys.executable).parent / "srt-station")
    bad = subprocess.run([exe, "sim", "fixture", "--port", "0", "--exception", "4@later"],
                         capture_output=True, text=True, timeout=30)
    assert bad.returncode == 2 and "use CODE@req=N or CODE@t=SECONDS" in bad.stderr

    pairs = []
    for _ in range(2):
        m, s = os.openpty()
        tty.setraw(m)
        tty.setraw(s)
        pairs.append((m, s, os.ttyname(s)))
    (ma, sa, path_a), (mb, sb, path_b) = pairs
    stop = threading.Event()

    def bridge() -> None:
        import select

        while not stop.is_set():
            ready, _, _ = select.select([ma, mb], [], [], 0.05)
            for fd in ready:
                data = os.read(fd, 4096)
                os.write(mb if fd == ma else ma, data)

    t = threading.Thread(target=bridge, daemon=True)
    t.start()
    proc = subprocess.Popen(
        [exe, "sim", "fixture", "--rtu", path_a, "--speed", "20", "--ring-mdeg", "25",
         "--idle-watchdog", "--minimal-map", "--exception", "4@req=5"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert "(Modbus RTU, 115200 baud, unit 1, speed 20x)" in proc.stdout.readline()
        assert proc.stdout.readline().strip() == (
            "behaviours: servo ring 25 mdeg at 2 Hz, idle watchdog, minimal map, "
            "1 injected exception(s)")

        async def drive() -> tuple:
            from station.fixture.client import ModbusFixture
            from station.fixture.settings import FixtureSettings

            events = []
            fx = ModbusFixture(FixtureSettings.from_dict({
                "transport": "rtu", "serial_port": path_b, "request_timeout_s": 0.5,
                "heartbeat_period_s": 0.05, "heartbeat_timeout_ms": 60000,
                "poll_interval_s": 0.01}), events.append)
            await fx.connect()
            try:
                await fx.fault_reset()
                await fx.enable()
                await fx.home(timeout_s=10)
                await fx.move_absolute("inner", 45.0, 60.0, 120.0)
                st = await fx.wait_in_position("inner", timeout_s=10)
                return st, fx.identity, events
            finally:
                await fx.close()

        st, ident, events = asyncio.run(drive())
        assert abs(st.inner.act_pos_deg - 45.0) < 0.01
        assert ident.reject_registers == {"inner": False, "outer": False}
        assert [e.data["modbus_exception"] for e in events] == [4]
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(10)
        stop.set()
        t.join(2)
        for fd in (ma, sa, mb, sb):
            os.close(fd)
