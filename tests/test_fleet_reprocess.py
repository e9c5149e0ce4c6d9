"""Re-processing on the fleet, as users run it: `fleet reprocess` queues, `fleet worker`
processes (two at once; one SIGKILLed in the middle of a job), on real runs of simulated
stations pushed into a real PostgreSQL cluster."""

from __future__ import annotations

import itertools
import json
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import psycopg
import pytest

from fleet import ingest, storage
from fleet.db import open_fleet
from station.mes.fleet import _recording_bytes
from station.mes.records import run_record
from station.store import open_database
from tests.fleet_support import CLI, clone_run, copy_db

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]

MODEL = "simulated navigation"
_copies = itertools.count(1)


def _push_all(url: str, db_path: Path, station: str) -> int:
    """Every run of a station database into the fleet, through fleet.ingest."""
    db = open_database(db_path)
    fleet = open_fleet(url, max_size=1)
    n = 0
    try:
        ids = [int(r[0]) for r in db.query("SELECT id FROM runs ORDER BY id")]
        for run_id in ids:
            with db.read() as conn:
                record = run_record(conn, run_id)
            profile = db.query_one("SELECT profile FROM runs WHERE id = ?", (run_id,))[0]
            pushed = ingest.parse_push(json.dumps(record).encode(), profile.encode(),
                                       _recording_bytes(db, run_id))
            with fleet.connection() as conn:
                ingest.store_run(conn, station, pushed)
            n += 1
    finally:
        fleet.close()
        db.close()
    return n


@pytest.fixture(scope="module")
def fleet_runs_template(twin_stations, pg_cluster, fleet_template, tmp_path_factory):
    """A fleet database with line-1's run and two copies of it, and line-2's run (four
    runs), pushed once for the module: (its name, the number of runs)."""
    name = "fleet_reprocess_runs"
    url = pg_cluster.create_database(name, template=fleet_template)
    one = copy_db(twin_stations["line-1"], tmp_path_factory.mktemp("reprocess"))
    for i in (1, 2):
        clone_run(one, 1, f"SN-COPY-{i}")
    n = _push_all(url, one, "line-1") + _push_all(url, twin_stations["line-2"], "line-2")
    try:
        yield name, n
    finally:
        pg_cluster.drop_database(name)


@pytest.fixture
def fleet_with_runs(pg_cluster, fleet_runs_template) -> Iterator[tuple[str, int]]:
    """A fresh copy of `fleet_runs_template` for the test: (its URL, the number of runs)."""
    template, n = fleet_runs_template
    name = f"fleet_reprocess_{next(_copies)}"
    url = pg_cluster.create_database(name, template=template)
    try:
        yield url, n
    finally:
        pg_cluster.drop_database(name)


def fleet(url: str, *args: str, timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, "fleet", *args, "--database", url], capture_output=True,
                          text=True, timeout=timeout)


def worker(url: str, *args: str) -> subprocess.Popen:
    return subprocess.Popen([*CLI, "fleet", "worker", "--database", url, "--poll-s", "0.2",
                             *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_two_workers_reprocess_a_batch_each_run_once_and_reproduce_the_station(
        fleet_with_runs):
    url, n = fleet_with_runs
    queued = fleet(url, "reprocess", "--model", MODEL, "--no-wait", "--json")
    assert queued.returncode == 0, queued.stderr
    batch = json.loads(queued.stdout)["batch"]
    workers = [worker(url, "--exit-when-idle", "--name", f"w{i}") for i in (1, 2)]
    for w in workers:
        _, err = w.communicate(timeout=180)
        assert w.returncode == 0, err
    watched = fleet(url, "reprocess", "--watch", str(batch), "--json")
    summary = json.loads(watched.stdout)
    assert watched.returncode == 0, summary
    assert (summary["total"], summary["done"], summary["failed"]) == (n, n, 0)
    assert summary["verdicts"] == {"PASS -> PASS": n}
    with psycopg.connect(url) as conn:
        rows = conn.execute(
            "SELECT c.job_id, c.errors, r.record -> 'coefficient_set', j.worker, c.verdicts "
            "FROM coefficient_sets c JOIN reprocess_jobs j ON j.id = c.job_id "
            "JOIN runs r ON r.id = c.run_id").fetchall()
        tr = storage.trend(conn, "kxx", batch=batch)
    assert len(rows) == n and len({r[0] for r in rows}) == n  # one set per job
    assert {r[3] for r in rows} <= {"w1", "w2"}
    for _, errors, original, _, verdicts in rows:
        # The same data, profile and pipeline as the station's: the same result.
        for p in original["parameters"]:
            assert errors[p["name"]] == pytest.approx(p["value"], rel=1e-9, abs=1e-15)
        assert {p["name"] for p in verdicts["parameters"]} == set(errors)
    assert tr.n_runs == n


def _wait_for_job(url: str, name: str) -> int:
    deadline = time.monotonic() + 60
    with psycopg.connect(url, autocommit=True) as conn:
        while time.monotonic() < deadline:
            job = conn.execute("SELECT id FROM reprocess_jobs WHERE worker = %s AND "
                               "state = 'running'", (name,)).fetchone()
            if job is not None:
                return int(job[0])
            time.sleep(0.02)
    raise AssertionError(f"worker {name} never took a job")


@pytest.mark.parametrize("sig, tries", [(signal.SIGKILL, 2), (signal.SIGTERM, 1)])
def test_a_worker_stopped_in_the_middle_of_a_job_has_it_done_once(fleet_with_runs, sig,
                                                                  tries):
    """SIGKILL: the job waits for its lease to run out and is claimed again (a second
    try). SIGTERM (or Ctrl-C): the worker hands it back at once, the try not counted."""
    url, n = fleet_with_runs
    batch = json.loads(fleet(url, "reprocess", "--model", MODEL, "--no-wait", "--json",
                             "--max-attempts", "3").stdout)["batch"]
    stopped = worker(url, "--name", "stopped", "--lease-s", "1.5")
    try:
        job = _wait_for_job(url, "stopped")
    finally:
        stopped.send_signal(sig)
        stopped.communicate(timeout=30)
    if sig == signal.SIGTERM:
        assert stopped.returncode == 130
        with psycopg.connect(url) as conn:
            assert conn.execute("SELECT state, attempts FROM reprocess_jobs WHERE id = %s",
                                (job,)).fetchone() == ("queued", 0)
    rescuer = worker(url, "--name", "rescuer", "--exit-when-idle")
    out, err = rescuer.communicate(timeout=180)
    assert rescuer.returncode == 0, err
    with psycopg.connect(url) as conn:
        states = conn.execute("SELECT state, count(*) FROM reprocess_jobs WHERE batch_id = %s "
                              "GROUP BY state", (batch,)).fetchall()
        attempts, by = conn.execute("SELECT attempts, worker FROM reprocess_jobs WHERE id = %s",
                                    (job,)).fetchone()
        sets = conn.execute("SELECT count(*), count(DISTINCT job_id) FROM coefficient_sets"
                            ).fetchone()
    assert states == [("done", n)]
    assert (attempts, by) == (tries, "rescuer")  # finished by the other worker
    assert sets == (n, n)  # one result per job
    assert f"job {job}: run" in out and f"(try {tries}) done" in out


def test_reprocessing_with_another_profile_judges_by_its_limits(fleet_with_runs, tmp_path):
    url, n = fleet_with_runs
    strict = tmp_path / "strict.toml"
    text = (Path(__file__).resolve().parents[1] / "profiles" / "default.toml").read_text()
    # The gyro scale factors' sigma limit far below what these runs can reach.
    strict.write_text(text.replace("max_sigma = 200", "max_sigma = 0.001", 1))
    queued = fleet(url, "reprocess", "--model", MODEL, "--profile", str(strict), "--no-wait",
                   "--json")
    batch = json.loads(queued.stdout)["batch"]
    w = worker(url, "--exit-when-idle")
    w.communicate(timeout=180)
    summary = json.loads(fleet(url, "reprocess", "--watch", str(batch), "--json").stdout)
    assert summary["verdicts"] == {"PASS -> FAIL": n}
    with psycopg.connect(url) as conn:
        reasons = conn.execute("SELECT result -> 'reasons' FROM coefficient_sets LIMIT 1"
                               ).fetchone()[0]
    assert any("kxx" in r or "uncertainty" in r for r in reasons), reasons


def test_reprocess_says_what_is_wrong(fleet_url):
    r = fleet(fleet_url, "reprocess", "--since", "yesterday", "--model", "X")
    assert r.returncode == 2 and "--since must be a date" in r.stderr
    # The fleet's rule for a time's offset, as its ingest and its API apply it.
    r = fleet(fleet_url, "reprocess", "--since", "9999-12-31T23:59:59-23:59", "--model", "X")
    assert r.returncode == 2 and "--since has the UTC offset -23:59" in r.stderr, r.stderr
    r = fleet(fleet_url, "reprocess", "--watch", "99")
    assert r.returncode == 2 and "no re-processing batch 99" in r.stderr
    r = fleet(fleet_url, "reprocess", "--model", "NOTHING", "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["total"] == 0
