"""Retention (issue 20): `db prune --raw-before DATE` removes the raw data of old ended
runs that the fleet holds, and nothing else.

A real station database (a simulated calibration and copies of it, tests/fleet_support)
pushes its runs to a real fleet server process on the suite's PostgreSQL; one run's
recording is then taken off the fleet, and one run is made after the push. `db prune`
asks the fleet for each run's digest: the runs it holds lose their raw data (the file
shrinks), the other two keep them; every record, coefficient set, sequence, digest and
certificate stays, and each says where the raw data are. `--force --yes` removes the
rest and records that no fleet confirmed a copy.
"""

from __future__ import annotations

import json
import sqlite3
import subprocess
from datetime import UTC, datetime, timedelta
from pathlib import Path

import psycopg
import pytest

from station.certificate import certificate
from station.mes import retention
from station.mes.records import run_record
from station.store import open_database
from station.store import prune as prune_store
from station.store.runs import solved_verdicts
from tests.fleet_support import CLI, FleetProcess, clone_run, copy_db, create_token
from tests.pgcluster import free_port
from tests.test_fleet_push import push

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]

TABLES_KEPT = ("runs", "sequence_results", "coefficient_sets", "recording_digests", "events")


def counts(db: Path, run_id: int) -> dict[str, int]:
    con = sqlite3.connect(db)
    try:
        key = {"runs": "id"}
        return {t: con.execute(f"SELECT count(*) FROM {t} WHERE {key.get(t, 'run_id')} = ?",
                               (run_id,)).fetchone()[0] for t in (*TABLES_KEPT, "raw_chunks")}
    finally:
        con.close()


def prune(db: Path, url: str, token: str, *extra: str) -> dict:
    tomorrow = (datetime.now(UTC) + timedelta(days=1)).date().isoformat()
    p = subprocess.run([*CLI, "db", "prune", "--raw-before", tomorrow, "--db", str(db),
                        "--fleet-url", url, "--fleet-token", token, "--json", *extra],
                       capture_output=True, text=True, timeout=180, stdin=subprocess.DEVNULL)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


def test_prune_removes_only_what_the_fleet_holds_and_gives_the_space_back(
        twin_stations, fleet_url, tmp_path):
    db = copy_db(twin_stations["line-1"], tmp_path)
    pushed = [1] + [clone_run(db, 1, f"SN-COPY-{i}") for i in range(1, 4)]
    token = create_token(fleet_url, "line-1", "push")
    with FleetProcess(fleet_url, free_port()) as fleet:
        rc, summary = push(db, fleet.url, token)
        assert rc == 0 and summary["new"] == len(pushed), summary
        # The fleet loses one recording; one run is made after the push.
        with psycopg.connect(fleet_url) as conn:
            conn.execute("DELETE FROM recordings WHERE run_id = (SELECT r.id FROM runs r "
                         "JOIN stations s ON s.id = r.station_id WHERE s.name = 'line-1' "
                         "AND r.station_run_id = %s)", (pushed[1],))
        later = clone_run(db, 1, "SN-LATER")
        before = {r: counts(db, r) for r in [*pushed, later]}
        size_before = db.stat().st_size

        held = [pushed[0], *pushed[2:]]
        # What `[storage] keep_raw_days` asks too (station.mes.retention).
        store = open_database(db, upgrade=False)
        try:
            runs = prune_store.candidates(store, "9999-01-01")
            assert sorted(retention.confirmed(runs, fleet.url, token)) == held
        finally:
            store.close()
        result = prune(db, fleet.url, token)
        assert result["pruned"] == held and result["held_by_fleet"] == held
        assert sorted(result["kept"]) == [pushed[1], later] and result["forced"] == []
        for r in held:
            after = counts(db, r)
            assert after["raw_chunks"] == 0
            assert after["recording_digests"] == 1  # made before the data went, kept
            assert {t: after[t] for t in TABLES_KEPT if t != "recording_digests"} == \
                {t: before[r][t] for t in TABLES_KEPT if t != "recording_digests"}
        for r in (pushed[1], later):  # nothing the fleet does not hold is removed
            assert counts(db, r)["raw_chunks"] == before[r]["raw_chunks"] > 0
        size_after = db.stat().st_size
        assert result["bytes_after"] == size_after < size_before
        # The three runs' raw data were about 3/5 of the file.
        assert size_after < size_before * 0.6, (size_before, size_after)

        # Where the raw data are: the record (API), the certificate.
        store = open_database(db, upgrade=False)
        try:
            with store.read() as conn:
                record = run_record(conn, pushed[0])
                untouched = run_record(conn, pushed[1])
            gone = record["raw_data_pruned"]
            assert gone["held_by"] == "fleet" and gone["fleet_url"] == fleet.url
            assert gone["fleet_sha256"] == gone["sha256"] and len(gone["sha256"]) == 64
            assert "pruned on" in gone["description"] and gone["sha256"] in gone["description"]
            assert "raw_data_pruned" not in untouched
            cert = certificate(record, solved_verdicts(store, pushed[0]))
            assert cert.raw_data == gone["description"]
        finally:
            store.close()

        # --force --yes takes the rest, saying no fleet confirmed them.
        forced = prune(db, fleet.url, token, "--force", "--yes")
        assert sorted(forced["pruned"]) == sorted(forced["forced"]) == [pushed[1], later]
        assert counts(db, later)["raw_chunks"] == 0
        store = open_database(db, upgrade=False)
        try:
            with store.read() as conn:
                desc = run_record(conn, later)["raw_data_pruned"]
            assert desc["forced"] and desc["held_by"] is None
            assert store.integrity_check() == "ok"
        finally:
            store.close()


def test_force_without_yes_asks_and_without_a_terminal_removes_nothing(twin_stations,
                                                                        tmp_path):
    db = copy_db(twin_stations["line-1"], tmp_path)
    tomorrow = (datetime.now(UTC) + timedelta(days=1)).date().isoformat()
    p = subprocess.run([*CLI, "db", "prune", "--raw-before", tomorrow, "--db", str(db),
                        "--force"], capture_output=True, text=True, timeout=120,
                       stdin=subprocess.DEVNULL)
    assert p.returncode == 2, p.stdout
    assert "--force removes the raw data of 1 runs" in p.stderr
    assert "--yes" in p.stderr
    assert counts(db, 1)["raw_chunks"] > 0


def test_keep_raw_days_needs_a_fleet_and_raw_buffer_s_is_read(tmp_path):
    from station.config import ConfigError, load_station_config

    text = (Path(__file__).resolve().parent.parent / "station.example.toml").read_text()
    cfg = tmp_path / "station.toml"
    cfg.write_text(text.replace("[storage]\n", "[storage]\nraw_buffer_s = 30\n", 1))
    assert load_station_config(cfg).raw_buffer_s == 30.0
    assert load_station_config(cfg).keep_raw_days is None
    cfg.write_text(text.replace("[storage]\n", "[storage]\nkeep_raw_days = 90\n", 1))
    with pytest.raises(ConfigError, match="keep_raw_days' needs \\[fleet\\] url"):
        load_station_config(cfg)
