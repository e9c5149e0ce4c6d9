"""`srt-station db backup` while `calibrate --sim` runs, and `db restore` of the copy.

A real calibration (the simulated fixture on Modbus loopback, KVH packets on a pty, at
high speed on a short profile) runs in a subprocess on a database that already holds a
finished run; `db backup` copies it while raw chunks are being written. The run must PASS
with every sample stored, a restore onto the running station must be refused, and the
copies restore to databases whose runs, coefficients and recording digests equal the
original's.
"""

from __future__ import annotations

import itertools
import json
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from station.cli import main
from station.store import Database, open_database
from station.store.backup import BackupError, backup, holders, restore
from station.store.repack import recording_sha256
from tests.test_api_support import store_calibrated_run

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

REPO = Path(__file__).resolve().parents[1]


def _short_profile(tmp_path: Path) -> Path:
    text = (REPO / "profiles" / "default.toml").read_text()
    text = text.replace("length_s = 10.0", "length_s = 2.0").replace(
        'name = "default"', 'name = "backup-test"')
    path = tmp_path / "short.toml"
    path.write_text(text)
    return path


def _facts(path: Path) -> dict[str, object]:
    """What a restore must give back: runs, coefficient sets, recording digests."""
    conn = sqlite3.connect(path)
    conn.row_factory = sqlite3.Row
    try:
        conn.execute("BEGIN")
        runs = [tuple(r) for r in conn.execute(
            "SELECT id, status, outcome, duration_s, result FROM runs ORDER BY id")]
        coefficients = [tuple(r) for r in conn.execute(
            'SELECT id, run_id, kind, "values", errors, sigma FROM coefficient_sets ORDER BY id')]
        digests = {r[0]: recording_sha256(conn, r[0]) for r in runs}
        conn.execute("COMMIT")
    finally:
        conn.close()
    return {"runs": runs, "coefficients": coefficients, "digests": digests}


def test_backup_during_a_calibration_restores_to_the_same_database(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "station.db"
    with open_database(path) as db:
        store_calibrated_run(db, "SN-BEFORE")
    calibrate = subprocess.Popen(
        [sys.executable, "-m", "station.cli", "calibrate", "--sim", "--speed", "40", "--rate",
         "200", "--serial", "SN-DURING", "--seed", "3", "--profile",
         str(_short_profile(tmp_path)), "--db", str(path), "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        with Database(path) as db:  # until the run is writing raw data
            deadline = time.monotonic() + 120
            while db.query_one("SELECT count(*) FROM raw_chunks WHERE run_id = 2")[0] < 20:
                assert calibrate.poll() is None, calibrate.communicate()
                assert time.monotonic() < deadline, "the calibration wrote no raw data"
                time.sleep(0.2)
        during = tmp_path / "during.db"
        assert main(["db", "backup", "--db", str(path), "--out", str(during), "--json"]) == 0
        done = json.loads(capsys.readouterr().out)
        assert done["check"]["integrity"] == "ok" and done["check"]["recording_run_id"] == 1
        assert calibrate.poll() is None, "the backup was not taken during the run"
        assert holders(path)  # the station has the database open: restore refuses
        assert main(["db", "restore", str(during), "--db", str(path)]) == 2
        assert "open in another process" in capsys.readouterr().err
        out, err = calibrate.communicate(timeout=240)
    finally:
        if calibrate.poll() is None:
            calibrate.kill()
    result = json.loads(out)
    assert result["outcome"] == "PASS", (result["reasons"], err[-2000:])
    with Database(path) as db:  # every sample stored: no gap in any completed attempt
        missing = db.query_one("SELECT SUM(missing), SUM(crc_errors) FROM raw_chunks "
                               "WHERE run_id = 2")
        assert tuple(missing) == (0, 0)
        for row in db.query("SELECT seq_key, attempt FROM sequence_results WHERE run_id = 2 "
                            "AND status = 'ok'"):
            chunks = db.query(
                "SELECT first_sample_index, n FROM raw_chunks WHERE run_id = 2 AND seq_key = ? "
                "AND attempt = ? ORDER BY first_sample_index", (row[0], row[1]))
            assert all(a[0] + a[1] == b[0] for a, b in itertools.pairwise(chunks))
    original = _facts(path)

    # The copy made during the run: the run before it whole, the running one as it was.
    restored = tmp_path / "restored-during.db"
    assert main(["db", "restore", str(during), "--db", str(restored)]) == 0
    got = _facts(restored)
    assert got["runs"][0] == original["runs"][0] and got["runs"][1][1] == "running"
    assert got["digests"][1] == original["digests"][1]
    assert got["coefficients"] == [c for c in original["coefficients"] if c[1] == 1]

    # A copy of the stopped station, restored in place of its database: all equal.
    after = tmp_path / "after.db"
    backup(path, after)
    capsys.readouterr()
    assert main(["db", "restore", str(after), "--db", str(path)]) == 0
    assert "kept as" in capsys.readouterr().out
    assert _facts(path) == original
    assert original["digests"][2] is not None and len(original["coefficients"]) >= 2


def test_a_damaged_backup_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "station.db"
    open_database(path).close()
    bad = tmp_path / "bad.db"
    bad.write_bytes(b"SQLite format 3\x00" + b"\x00" * 200)
    with pytest.raises(BackupError, match=r"bad\.db"):
        restore(bad, path)
    assert path.exists() and not list(tmp_path.glob("station.db.replaced-*"))


def test_the_writer_goes_on_committing_while_the_backup_copies(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """In process, without a station: a writer thread commits a raw chunk after every step
    of the copy; each commit returns at once, and the copy is the snapshot it started on."""
    import numpy as np

    from station.imu.settings import ImuSettings
    from station.store import backup as backup_store
    from station.store import raw as raw_store
    from tests.stored_runs import imu_packets, store_light_run

    kvh = ImuSettings(port="sim", sample_rate_hz=1000.0)
    path = tmp_path / "station.db"
    db = open_database(path)
    run_id = store_light_run(db, "SN-BUSY")

    def write_chunk(first: int) -> None:
        noise = np.random.default_rng(first).standard_normal((2, 1000, 3))
        packets, arrays = imu_packets(kvh, 1e-5 + 1e-6 * noise[0], 1e-2 + 1e-5 * noise[1],
                                      first)
        db.submit(lambda conn: raw_store.add_chunk(
            conn, run_id=run_id, phase="calibration", seq_key="s0", attempt=1,
            first_sample_index=first, packets=packets, imu=kvh, **arrays)).result(timeout=5)

    for i in range(100):  # a few MB to copy
        write_chunk(1000 * i)
    committed: list[int] = []

    def step(done: int, total: int) -> None:  # between two steps of the copy
        write_chunk(1000 * (100 + len(committed)))
        committed.append(done)

    monkeypatch.setattr(backup_store, "STEP_PAGES", 16)
    try:
        result = backup(path, tmp_path / "copy.db", on_progress=step)
        assert len(committed) > 20 and committed == sorted(committed)  # never restarted
        copy = Database(tmp_path / "copy.db")
        try:
            assert copy.query_one("SELECT count(*) FROM raw_chunks")[0] == 100
        finally:
            copy.close()
        assert db.query_one("SELECT count(*) FROM raw_chunks")[0] == 100 + len(committed)
        assert result.check.runs == 1
    finally:
        db.close()


HOLDER = """
import sqlite3, sys
conn = sqlite3.connect(sys.argv[1])
conn.execute("SELECT count(*) FROM runs").fetchone()  # open, idle, as a station between writes
print("open", flush=True)
sys.stdin.readline()
"""


def test_restore_is_refused_while_another_process_has_the_database_open(tmp_path: Path) -> None:
    path = tmp_path / "station.db"
    open_database(path).close()
    copy = tmp_path / "copy.db"
    backup(path, copy)
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(path)], text=True,
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "open"
        assert holders(path)
        with pytest.raises(BackupError, match="open in another process"):
            restore(copy, path)
    finally:
        holder.communicate("\n", timeout=30)
    assert not holders(path)
    assert restore(copy, path).replaced is not None
