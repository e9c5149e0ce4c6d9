"""What docs/formats.md promises of real runs (issue 26): the fields of `process --json`
(section 2) and `calibrate --json` (section 5), and the exit codes of the documented error
cases (section 5's table, each row run as written). The tables are read with the parser of
tests/test_formats_doc.py."""

from __future__ import annotations

import json
import re
import socket
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from station.config import REPO_ROOT
from tests.test_formats_doc import DOC, rows_of

BIN = Path(sys.executable).parent
STATION = str(BIN / "srt-station")
SPAN = re.compile(r"`(\w+)(?:\[\])?`")


def spans(text: str) -> set[str]:
    """The field names written as code in `text` (`sequences[]` is `sequences`)."""
    return set(SPAN.findall(text))


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A short simulated recording and its truth file."""
    folder = tmp_path_factory.mktemp("formats")
    rec, truth = folder / "rec.npz", folder / "truth.json"
    subprocess.run([STATION, "simulate", "--out", str(rec), "--truth-out", str(truth),
                    "--sequences", "1,2,3,4,5,6", "--window-s", "2", "--settle-s", "0.5",
                    "--sample-rate", "200"], check=True, capture_output=True, timeout=120)
    return rec, truth


def test_process_json_has_the_documented_fields(recording: tuple[Path, Path]) -> None:
    rec, truth = recording
    p = subprocess.run([STATION, "process", str(rec), "--json", "--truth", str(truth)],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode in (0, 3), p.stderr
    out = json.loads(p.stdout)
    rows = rows_of("2", ["field", "meaning"])
    documented = set().union(*(spans(r["field"]) for _, r in rows))
    assert set(out) == documented, (f"documented only: {sorted(documented - set(out))}; "
                                    f"printed only: {sorted(set(out) - documented)}")
    per_sequence = next(r["meaning"] for _, r in rows if r["field"] == "`sequences[]`")
    assert set(out["sequences"][0]) == spans(per_sequence)
    text = DOC.read_text()
    start = text.index("`quality` holds, per sequence:")
    quality = spans(text[start:text.index("\n\n", start)]) - {"quality"}
    assert set(out["sequences"][0]["quality"]) == quality


@pytest.mark.slow
@pytest.mark.calibration
def test_calibrate_json_has_the_documented_fields_and_the_configs_station_name(
        tmp_path: Path) -> None:
    """`calibrate --sim --config` is the config's station (issue 19): its runs carry its
    [station] name. A short profile: the fields, not the accuracy, are tested here."""
    (tmp_path / "short.toml").write_text(
        '[profile]\nname = "short"\nversion = 1\n[sequences]\norder = ["1", "2", "3"]\n'
        '[windows]\nlength_s = 2.0\n[motion]\nsettle_s = 0.5\n')
    config = (REPO_ROOT / "station.example.toml").read_text()
    config = re.sub(r'(?m)^name = .*$', 'name = "line-7"', config, count=1)
    config = re.sub(r'(?m)^database = .*$', 'database = "cal.db"', config, count=1)
    config = re.sub(r'(?m)^profile = .*$', 'profile = "short.toml"', config, count=1)
    (tmp_path / "station.toml").write_text(config)
    p = subprocess.run([STATION, "calibrate", "--sim", "--config", "station.toml", "--serial",
                        "SN-DOC-1", "--rate", "200", "--json"], capture_output=True, text=True,
                       timeout=240, cwd=tmp_path)
    out = json.loads(p.stdout)
    # The simulator is paced by the station (issue 19): a loaded machine makes the run
    # slower, never ABORTED; three sequences cannot observe every parameter, so FAIL.
    assert out["outcome"] in ("PASS", "FAIL"), (out["outcome"], out.get("reasons"), p.stderr)
    assert p.returncode == {"PASS": 0, "FAIL": 1}[out["outcome"]]
    rows = [r for heading, r in rows_of("5", ["field", "meaning"]) if heading == "calibrate"]
    documented = set().union(*(spans(r["field"]) for r in rows))
    # Only with --resume.
    optional = {"resumed", "sequences_reused"}
    assert set(out) <= documented and documented - set(out) <= optional, (
        f"documented only: {sorted(documented - set(out))}; "
        f"printed only: {sorted(set(out) - documented)}")
    names = sqlite3.connect(tmp_path / "cal.db").execute(
        "SELECT s.name FROM runs r JOIN stations s ON s.id = r.station_id").fetchall()
    assert names == [("line-7",)]


# -- the exit codes of the documented error cases --------------------------------------


def error_cases() -> list[dict[str, str]]:
    return [r for _, r in rows_of("5", ["case", "command", "exit", "stderr"])]


@pytest.fixture
def files(tmp_path: Path, recording: tuple[Path, Path]):
    """What the `{...}` of the table's commands stand for."""
    (tmp_path / "junk.npz").write_text("not a recording")
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        yield {"not_a_recording": str(tmp_path / "junk.npz"), "recording": str(recording[0]),
               "missing": str(tmp_path / "missing"), "db": str(tmp_path / "s.db"),
               "busy_port": str(busy.getsockname()[1])}


def test_the_error_cases_are_documented() -> None:
    cases = {r["case"] for r in error_cases()}
    assert len(cases) >= 8


@pytest.mark.parametrize("case", error_cases(), ids=lambda r: r["case"])
def test_documented_exit_code(case: dict[str, str], files: dict[str, str]) -> None:
    command = case["command"].strip("`").replace("\\|", "|").format(**files)
    command = command.replace("srt-station", STATION, 1)
    p = subprocess.run(["bash", "-o", "pipefail", "-c", command], capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == int(case["exit"]), p.stderr
    assert "Traceback" not in p.stderr
    want = case["stderr"].strip("`")
    if not want:
        assert p.stderr == ""
    elif want.startswith("srt-station "):  # the one line of a CLI error
        assert len(p.stderr.strip().splitlines()) == 1 and p.stderr.startswith(want), p.stderr
    else:
        assert want in p.stderr
