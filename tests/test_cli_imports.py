"""What `srt-station` imports: commands load only what they use (issue 9 part 5).

Deterministic guards, not timings: each case runs in a fresh interpreter and lists the
modules it imported. `--help` of every command, and a whole `process` of a recording, must
not load the web stack, Modbus or scipy; the parsers that need no numerical constants must
not load numpy either. tests/bench/bench_cli.py measures what this buys.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from station.cli import COMMANDS
from station.recording import save_recording
from station.sim.physics.scenario import ScenarioConfig, simulate_run

#: Never needed before a command's own work starts, nor by offline processing.
HEAVY = ("fastapi", "starlette", "uvicorn", "pymodbus", "jinja2", "scipy")
#: Commands whose options need no numerical constants (grades, Table 1, codecs) to build.
NO_NUMPY_HELP = ("", "process", "calibrate", "db", "fixture", "serve", "user", "token", "push",
                 "fleet")

_LIST_MODULES = r"""
import contextlib, io, json, sys
from station import cli
with contextlib.redirect_stdout(io.StringIO()):
    try:
        code = cli.main(sys.argv[1:])
    except SystemExit as e:  # --help exits
        code = e.code
print(json.dumps({"code": code, "modules": sorted(sys.modules)}))
"""


def _modules(*argv: str) -> set[str]:
    r = subprocess.run([sys.executable, "-c", _LIST_MODULES, *argv],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.splitlines()[-1])
    assert out["code"] in (0, None), (argv, out["code"], r.stderr)
    return {m.split(".")[0] for m in out["modules"]}


def test_every_command_is_guarded() -> None:
    names = {name for name, _, _ in COMMANDS}
    assert names == {"simulate", "process", "design", "imu", "fixture", "sim", "calibrate",
                     "db", "serve", "user", "token", "push", "fleet"}


@pytest.mark.parametrize("command", ["", *(name for name, _, _ in COMMANDS)])
def test_help_imports_no_heavy_package(command: str) -> None:
    loaded = _modules(*([command] if command else []), "--help")
    assert not loaded & set(HEAVY), f"`srt-station {command} --help` imported {loaded & set(HEAVY)}"
    if command in NO_NUMPY_HELP:
        assert "numpy" not in loaded, f"`srt-station {command} --help` imported numpy"


def test_help_lists_every_command() -> None:
    r = subprocess.run([sys.executable, "-m", "station.cli", "--help"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0
    for name, _, summary in COMMANDS:
        assert name in r.stdout and summary.split()[0] in r.stdout


def test_process_loads_no_web_stack_modbus_or_scipy(tmp_path: Path) -> None:
    rec, _ = simulate_run(ScenarioConfig(grade="tactical", seed=3, sample_rate_hz=50.0))
    path = tmp_path / "rec.npz"
    save_recording(path, rec)
    loaded = _modules("process", str(path), "--json")
    assert "numpy" in loaded and "station" in loaded  # it did run the pipeline
    assert not loaded & set(HEAVY), f"`srt-station process` imported {loaded & set(HEAVY)}"
