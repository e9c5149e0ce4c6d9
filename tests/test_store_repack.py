"""A database written by the first format (arrays and packets in every chunk) converted
by `srt-station db upgrade`: interrupted and resumed, every run's recording bytes the same,
the space given back."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from station.cli import main
from station.imu.settings import ImuSettings
from station.recording import recording_to_bytes
from station.sim.physics import ScenarioConfig
from station.store import Database, open_database
from station.store import repack as repack_store
from station.store.stored_run import read_stored_run
from tests.stored_runs import (
    SITE,
    add_first_format_chunk,
    imu_packets,
    store_light_run,
    store_simulated_run,
)

KVH = ImuSettings(port="sim", sample_rate_hz=100.0)
STIM = ImuSettings(port="sim", codec="stim300", sample_rate_hz=125, accel_range_g=5)


def _first_format_database(tmp_path: Path) -> tuple[Path, dict[int, str]]:
    """A database as the first format left it, at schema 0008: KVH and STIM300 runs whose
    chunks hold arrays and packets, one chunk without packets; and the SHA-256 of each
    run's recording then. (Stored by today's code, then the 0009 column taken away: the
    runner's finishing reads the schema it knows.)"""
    path = tmp_path / "station.db"
    db = open_database(path)
    try:
        for serial, imu in (("FF-KVH", KVH), ("FF-STIM", STIM)):
            store_simulated_run(db, _scenario(serial, imu), imu=imu, first_format=True)
        bare = store_light_run(db, "FF-BARE")
        _, arrays = imu_packets(KVH, np.full((10, 3), 1e-5), np.full((10, 3), 1e-3), 0)
        with db.write() as conn:
            add_first_format_chunk(conn, run_id=bare, seq_key="s0", attempt=1,
                                   first_sample_index=0, arrays=arrays, packets=None)
        digests = {rid: _digest(db, rid) for rid in (1, 2)}
        with db.write() as conn:
            conn.execute("ALTER TABLE raw_chunks DROP COLUMN decoding")
            conn.execute("DROP TABLE raw_pruned")  # 0010, taken away with 0009
            conn.execute("DELETE FROM schema_migrations WHERE version > 8")
            conn.execute("PRAGMA user_version = 8")
    finally:
        db.close()
    return path, digests


def _scenario(serial: str, imu: ImuSettings) -> ScenarioConfig:
    return ScenarioConfig(grade="navigation", seed=2, serial=serial,
                          sample_rate_hz=imu.sample_rate_hz, window_s=2.0, settle_s=1.0,
                          site=SITE)


def _digest(db: Database, run_id: int) -> str:
    """SHA-256 of the recording as `db export` and the download write it."""
    return hashlib.sha256(recording_to_bytes(read_stored_run(db, run_id).recording())
                          ).hexdigest()


def test_upgrade_converts_run_by_run_resumes_after_an_interruption_and_gives_space_back(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path, before = _first_format_database(tmp_path)
    size_before = repack_store.file_bytes(str(path))
    with Database(path) as db:
        assert db.migrate() == [9, 10]
        with db.read() as conn:
            runs, samples = repack_store.pending(conn)
        assert runs == [1, 2]

        seen = 0.0

        def interrupt(n: float) -> None:  # Ctrl-C in the middle of the second run
            nonlocal seen
            seen += n
            if seen > samples * 0.75:
                raise KeyboardInterrupt

        with pytest.raises(KeyboardInterrupt):
            repack_store.repack(db, on_samples=interrupt)
        with db.read() as conn:
            assert repack_store.pending(conn)[0] == [2]  # run 1 committed, run 2 rolled back
        assert db.integrity_check() == "ok"
        assert _digest(db, 1) == before[1] and _digest(db, 2) == before[2]

    assert main(["db", "status", "--db", str(path)]) == 1
    assert "1 runs hold raw data in the first format" in capsys.readouterr().out
    assert main(["db", "upgrade", "--db", str(path)]) == 0  # resumed where it stopped
    out = capsys.readouterr().out
    assert "raw data of 1 runs stored once" in out

    with Database(path) as db:
        codecs = {tuple(r) for r in db.query(
            "SELECT run_id, codec, arrays IS NULL FROM raw_chunks GROUP BY run_id, codec")}
        assert codecs == {(1, "zstd-packets", 1), (2, "zstd-packets", 1), (3, "npz", 0)}
        for rid, sha in before.items():
            assert _digest(db, rid) == sha, f"run {rid}'s recording changed"
        kvh = db.query_one("SELECT DISTINCT decoding FROM raw_chunks WHERE run_id = 1")[0]
        assert ImuSettings.from_decoding(json.loads(kvh)).codec == "kvh1750"
        assert db.integrity_check() == "ok"
        size_after = repack_store.file_bytes(str(path))
        assert size_after < 0.45 * size_before, (size_before, size_after)
        # The same run stored by today's writer gives the same recording bytes.
        again = store_simulated_run(db, _scenario("FF-KVH", KVH), imu=KVH)
        assert _digest(db, again) == before[1]
    assert main(["db", "upgrade", "--db", str(path)]) == 0  # nothing left to do
    assert "stored once" not in capsys.readouterr().out
    assert main(["db", "status", "--db", str(path)]) == 0


def test_a_chunk_no_setting_decodes_exactly_is_kept_readable(db: Database) -> None:
    run_id = store_light_run(db, "FF-ODD")
    packets, arrays = imu_packets(KVH, np.full((20, 3), 1e-5), np.full((20, 3), 1e-3), 0)
    odd = {**arrays, "dtheta": arrays["dtheta"] + 1e-12}  # not what the packets say
    with db.write() as conn:
        add_first_format_chunk(conn, run_id=run_id, seq_key="s0", attempt=1,
                               first_sample_index=0, arrays=odd, packets=packets)
    report = repack_store.repack(db, vacuum=False)
    assert (report.runs, report.chunks, report.kept) == (1, 0, 1)
    row = db.query_one("SELECT codec, arrays IS NOT NULL, packets IS NOT NULL FROM raw_chunks")
    assert tuple(row) == ("npz", 1, 1)
