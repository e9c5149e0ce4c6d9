"""`srt-station calibrate` argument and configuration errors: one line, no traceback."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest

from station.cli import main
from station.config import REPO_ROOT


def test_needs_sim_or_config(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["calibrate", "--serial", "X"]) == 2
    assert "give --sim for the simulator, or --config" in capsys.readouterr().err


def test_resume_without_interrupted_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                        ) -> None:
    assert main(["calibrate", "--sim", "--resume", "--db", str(tmp_path / "s.db")]) == 2
    assert "no interrupted run" in capsys.readouterr().err


def test_bad_profile_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "p.toml"
    bad.write_text("[profile]\nname = 'x'\n")
    assert main(["calibrate", "--sim", "--serial", "X", "--db", str(tmp_path / "s.db"),
                 "--profile", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "Config 'profile.version' is missing, and has no default." in err
    assert "Traceback" not in err


def test_unreachable_fixture_is_one_line(tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = tmp_path / "station.toml"
    cfg.write_text((REPO_ROOT / "station.example.toml").read_text()
                   .replace("port = 502", f"port = {port}")
                   .replace('port = "/dev/ttyUSB0"', f'port = "{tmp_path / "no-imu"}"')
                   .replace('database = "var/station.db"', 'database = "s.db"')
                   .replace('profile = "profiles/default.toml"',
                            f'profile = "{REPO_ROOT / "profiles" / "default.toml"}"'))
    assert main(["calibrate", "--config", str(cfg), "--serial", "SN-0001"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("srt-station calibrate: cannot start the station:")
    assert "\n" not in err


@pytest.mark.parametrize(("args", "words"), [
    (["--slots", "4", "--serial", "A,B"], "--serial gives 2 serial numbers for 4 slots"),
    (["--serial", "A,B"], "--serial gives 2 serial numbers for 1 slot:"),
    (["--slots", "3", "--serial", ",,"], "--serial names no unit"),
    (["--slots", "0", "--serial", "A"], "--slots 0: give 1 to 64 simulated units"),
])
def test_slots_and_serials_must_agree(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                      args: list[str], words: str) -> None:
    # Issue 13: one serial per slot, refused before any simulator or fixture is started.
    db = tmp_path / "s.db"
    assert main(["calibrate", "--sim", *args, "--db", str(db)]) == 2
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err


def test_slots_need_the_simulator(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "station.toml"
    cfg.write_text((REPO_ROOT / "station.example.toml").read_text())
    assert main(["calibrate", "--config", str(cfg), "--slots", "2", "--serial", "A,B",
                 "--db", str(tmp_path / "s.db"),
                 "--profile", str(REPO_ROOT / "profiles" / "default.toml")]) == 2
    assert "--slots is for the simulator" in capsys.readouterr().err
