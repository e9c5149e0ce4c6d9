"""The station's side of the fleet: which runs are queued, and what a refusal does."""

from __future__ import annotations

import json
import sqlite3
import subprocess
from pathlib import Path

import pytest

from station.mes import fleet
from station.store import open_database
from station.store import runs as run_store
from tests.fleet_support import CLI, FleetProcess, clone_run, copy_db, create_token
from tests.pgcluster import free_port
from tests.stored_runs import new_run, store_light_run

pytestmark = pytest.mark.timeout(180)


def _fleet_rows(db) -> list[tuple[int, str]]:
    return [(int(r[0]), str(r[1])) for r in db.query(
        "SELECT run_id, status FROM outbox WHERE destination = 'fleet' ORDER BY run_id")]


def test_every_ended_run_is_queued_once_and_a_running_one_when_it_ends(tmp_path):
    db = open_database(tmp_path / "station.db")
    try:
        old = [store_light_run(db, f"SN-{i}", outcome) for i, outcome in
               enumerate(("PASS", "FAIL", "ABORTED"))]
        with db.write() as conn:
            running = run_store.create_run(conn, new_run("SN-RUN"))
        sweep = fleet.EndedRunSweep(db)
        assert sweep() == 3  # the back-fill: every ended run, aborted ones too
        assert sweep() == 0 and fleet.queue_ended_runs(db, None) == 0  # never twice
        with db.write() as conn:
            run_store.finish_run(conn, running, outcome="PASS", reasons=[], duration_s=1.0)
        newer = store_light_run(db, "SN-NEW")
        assert sweep() == 2
        assert _fleet_rows(db) == [(i, "pending") for i in sorted([*old, running, newer])]
        # The MES pusher does not see the fleet's rows, nor the fleet's the MES's.
        from station.store import outbox

        assert all(r.destination == "mes" for r in outbox.due(db, "9999", 100))
        assert len(outbox.due(db, "9999", 100, destination="fleet")) == 5
        payload = json.loads(outbox.due(db, "9999", 1, destination="fleet")[0].payload)
        assert payload["serial"] == "SN-0" and payload["outcome"] == "PASS"
    finally:
        db.close()


def _push(db: Path, url: str, token: str) -> tuple[int, dict]:
    p = subprocess.run([*CLI, "push", "--db", str(db), "--fleet-url", url, "--fleet-token",
                        token, "--json"], capture_output=True, text=True, timeout=120)
    return p.returncode, json.loads(p.stdout)


def test_a_revoked_token_keeps_the_runs_until_a_valid_one_is_given(
        twin_stations, fleet_url, tmp_path):
    db = copy_db(twin_stations["line-1"], tmp_path)
    token = create_token(fleet_url, "line-1", "push")
    subprocess.run([*CLI, "fleet", "token", "revoke", "line-1", "--database", fleet_url],
                   check=True, capture_output=True, timeout=60)
    with FleetProcess(fleet_url, free_port()) as server:
        rc, summary = _push(db, server.url, token)
        assert rc == 1 and summary["pending"] == 1 and not summary["refused"]
        assert "401" in summary["problem"]
        con = sqlite3.connect(db)
        last_error = con.execute("SELECT last_error FROM outbox WHERE destination = 'fleet'"
                                 ).fetchone()[0]
        con.close()
        assert "fleet answered HTTP 401" in last_error
        rc, summary = _push(db, server.url, create_token(fleet_url, "line-1", "push"))
        assert rc == 0 and (summary["new"], summary["pending"]) == (1, 0)


def test_a_replaced_station_database_is_refused_not_merged(twin_stations, fleet_url, tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    first = copy_db(twin_stations["line-1"], tmp_path / "a")
    # Another database under the same station name: its run 1 is another run.
    second = copy_db(twin_stations["line-1"], tmp_path / "b")
    con = sqlite3.connect(second)
    con.execute("UPDATE runs SET operator = 'someone else' WHERE id = 1")
    con.commit()
    con.close()
    token = create_token(fleet_url, "line-1", "push")
    with FleetProcess(fleet_url, free_port()) as server:
        assert _push(first, server.url, token)[0] == 0
        rc, summary = _push(second, server.url, token)
    assert rc == 1 and summary["pending"] == 0 and len(summary["refused"]) == 1
    assert "HTTP 409" in summary["refused"][0]
    assert "already pushed its run 1 with another record" in summary["refused"][0]
    con = sqlite3.connect(second)
    status, last_error = con.execute(
        "SELECT status, last_error FROM outbox WHERE destination = 'fleet'").fetchone()
    con.close()
    assert status == "failed" and "database replaced" in last_error


async def test_the_serving_pusher_delivers_runs_as_they_end(twin_stations, fleet_url, tmp_path):
    """What `serve` runs: the pusher back-fills the station's runs, then delivers each new
    one as it ends, without being asked."""
    import asyncio

    import psycopg

    path = copy_db(twin_stations["line-1"], tmp_path)
    token = create_token(fleet_url, "line-1", "push")
    db = open_database(path)

    def stored() -> int:
        with psycopg.connect(fleet_url) as conn:
            return int(conn.execute("SELECT count(*) FROM runs").fetchone()[0])

    async def until(n: int) -> None:
        for _ in range(300):
            if await asyncio.to_thread(stored) == n:
                return
            await asyncio.sleep(0.1)
        raise AssertionError(f"the fleet did not get to {n} runs")

    try:
        with FleetProcess(fleet_url, free_port()) as server:
            async with fleet.fleet_push(db, server.url, token, idle_poll_s=0.2):
                await until(1)  # the run that ended before the pusher started
                await asyncio.to_thread(clone_run, path, 1, "SN-LATER")
                await until(2)  # a run that ended while it served
        assert _fleet_rows(db) == [(1, "delivered"), (2, "delivered")]
    finally:
        db.close()
