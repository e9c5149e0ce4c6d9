"""Stations push to a fleet server, as users run them: real calibrations on the simulator
(real SQLite each), `srt-station push` and `srt-station fleet serve` as processes, a real
PostgreSQL cluster, and SIGKILL of either side in the middle of a delivery."""

from __future__ import annotations

import hashlib
import json
import signal
import sqlite3
import subprocess
from pathlib import Path

import httpx
import psycopg
import pytest

from station.store import open_database
from station.store.tokens import create_token as station_token
from tests.fleet_support import (
    CLI,
    SERIAL,
    FleetProcess,
    Relay,
    clone_run,
    copy_db,
    create_token,
)
from tests.pgcluster import free_port
from tests.test_api_support import api_server

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]

def push(db: Path, url: str, token: str, timeout: float = 120) -> tuple[int, dict]:
    p = subprocess.run([*CLI, "push", "--db", str(db), "--fleet-url", url, "--fleet-token",
                        token, "--json"], capture_output=True, text=True, timeout=timeout)
    assert p.stdout.strip(), p.stderr
    return p.returncode, json.loads(p.stdout)


def start_push(db: Path, url: str, token: str) -> subprocess.Popen:
    return subprocess.Popen([*CLI, "push", "--db", str(db), "--fleet-url", url,
                             "--fleet-token", token, "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def fleet_runs(url: str) -> list[tuple[str, int, str | None]]:
    with psycopg.connect(url) as conn:
        return conn.execute(
            "SELECT s.name, r.station_run_id, r.recording_sha256 FROM runs r "
            "JOIN stations s ON s.id = r.station_id ORDER BY 1, 2").fetchall()


def outbox_states(db: Path) -> dict[str, int]:
    con = sqlite3.connect(db)
    try:
        return dict(con.execute("SELECT status, count(*) FROM outbox WHERE destination = "
                                "'fleet' GROUP BY status").fetchall())
    finally:
        con.close()


def station_recording(db_path: Path, run_id: int) -> bytes:
    """The recording as the station's own API serves it (GET /api/v1/runs/{id}/recording)."""
    db = open_database(db_path)
    try:
        _, secret = station_token(db, "test")
        with api_server(db) as server:
            r = httpx.get(f"{server.url}/api/v1/runs/{run_id}/recording",
                          headers={"Authorization": f"Bearer {secret}"}, timeout=60)
        assert r.status_code == 200, r.text
        return r.content
    finally:
        db.close()


def test_two_stations_calibrate_one_unit_and_the_fleet_has_its_whole_history(
        twin_stations, fleet_url, tmp_path):
    dbs = {name: copy_db(path, tmp_path) for name, path in twin_stations.items()}
    tokens = {name: create_token(fleet_url, name, "push") for name in dbs}
    reader = create_token(fleet_url, "mes", "read")
    with FleetProcess(fleet_url, free_port()) as fleet:
        for name, db in dbs.items():
            rc, summary = push(db, fleet.url, tokens[name])
            assert rc == 0, summary
            assert (summary["queued"], summary["new"], summary["pending"]) == (1, 1, 0)
        # Again: nothing to send, nothing stored twice.
        rc, summary = push(dbs["line-1"], fleet.url, tokens["line-1"])
        assert rc == 0 and (summary["queued"], summary["delivered"]) == (0, 0)
        headers = {"Authorization": f"Bearer {reader}"}
        unit = httpx.get(f"{fleet.url}/api/v1/units/{SERIAL}", headers=headers).json()
        assert sorted(r["station"] for r in unit["runs"]) == ["line-1", "line-2"]
        assert unit["current_coefficient_set"]["passed"] is True
        for r in unit["runs"]:
            got = httpx.get(f"{fleet.url}/api/v1/runs/{r['id']}/recording", headers=headers,
                            timeout=60)
            assert got.status_code == 200
            mine = station_recording(dbs[r["station"]], r["station_run_id"])
            assert got.content == mine  # byte for byte
            assert got.headers["etag"] == f'"{hashlib.sha256(mine).hexdigest()}"'
            record = httpx.get(f"{fleet.url}/api/v1/runs/{r['id']}", headers=headers).json()
            assert record["serial"] == SERIAL and record["outcome"] == "PASS"
            assert len(record["sequences"]) >= 17
    assert len(fleet_runs(fleet_url)) == 2


@pytest.fixture
def station_with_runs(twin_stations, tmp_path) -> tuple[Path, list[int]]:
    """line-1's database with its calibrated run and three copies of it (four real runs)."""
    db = copy_db(twin_stations["line-1"], tmp_path)
    ids = [1] + [clone_run(db, 1, f"SN-COPY-{i}") for i in range(1, 4)]
    return db, ids


def _assert_exactly_once(fleet_url: str, db: Path, ids: list[int]) -> None:
    stored = fleet_runs(fleet_url)
    assert [(s, i) for s, i, _ in stored] == [("line-1", i) for i in ids]
    assert all(sha for _, _, sha in stored)
    assert outbox_states(db) == {"delivered": len(ids)}


@pytest.mark.parametrize("moment", ["mid-request", "after-commit"])
def test_fleet_killed_in_the_middle_of_a_push_every_run_arrives_once(
        station_with_runs, fleet_url, moment):
    db, ids = station_with_runs
    token = create_token(fleet_url, "line-1", "push")
    fleet = FleetProcess(fleet_url, free_port()).start()
    relay = Relay(fleet.port, **({"cut_request_after": 200_000} if moment == "mid-request"
                                 else {"hold_response": True}))
    try:
        pusher = start_push(db, relay.url, token)
        assert relay.reached.wait(60), "the push never reached the moment of the kill"
        stored_before_kill = len(fleet_runs(fleet_url))
        fleet.kill()
        relay.release()
        out, err = pusher.communicate(timeout=120)
        summary = json.loads(out)
        assert pusher.returncode == 1 and summary["pending"] == len(ids), err
        assert "cannot reach the fleet" in summary["problem"] or "fleet" in summary["problem"]
        # mid-request: nothing was committed; after-commit: the first run was.
        assert stored_before_kill == (0 if moment == "mid-request" else 1)
        fleet.start()
        rc, summary = push(db, relay.url, token)
        assert rc == 0, summary
        assert summary["already_stored"] == stored_before_kill
        assert summary["new"] == len(ids) - stored_before_kill
        _assert_exactly_once(fleet_url, db, ids)
    finally:
        relay.close()
        fleet.stop()


@pytest.mark.parametrize("moment", ["mid-request", "after-commit"])
def test_station_pusher_killed_in_the_middle_of_a_delivery_every_run_arrives_once(
        station_with_runs, fleet_url, moment):
    db, ids = station_with_runs
    token = create_token(fleet_url, "line-1", "push")
    with FleetProcess(fleet_url, free_port()) as fleet:
        relay = Relay(fleet.port, **({"cut_request_after": 200_000} if moment == "mid-request"
                                     else {"hold_response": True}))
        try:
            pusher = start_push(db, relay.url, token)
            assert relay.reached.wait(60), "the push never reached the moment of the kill"
            pusher.send_signal(signal.SIGKILL)
            pusher.communicate(timeout=30)
            relay.release()
            stored = len(fleet_runs(fleet_url))
            assert stored == (0 if moment == "mid-request" else 1)
            assert outbox_states(db) == {"pending": len(ids)}  # the station never heard
            rc, summary = push(db, relay.url, token)
            assert rc == 0, summary
            assert (summary["already_stored"], summary["new"]) == (stored, len(ids) - stored)
            _assert_exactly_once(fleet_url, db, ids)
        finally:
            relay.close()
