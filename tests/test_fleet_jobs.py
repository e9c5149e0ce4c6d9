"""The re-processing queue on a real cluster: claims, leases, a lost worker, one result."""

from __future__ import annotations

import threading
import time
from datetime import timedelta

import psycopg
import pytest

from fleet import ingest, jobs
from fleet.parameters import Parameter
from tests.fleet_support import T0, record, record_bytes, tiny_recording

pytestmark = pytest.mark.timeout(120)


def _store(conn, station: str, run_id: int, serial: str, model: str, days: int,
           recording: bool = True) -> None:
    rec = record(run_id, serial, station, T0 + timedelta(days=days), model=model)
    pushed = ingest.parse_push(record_bytes(rec), b"{}",
                               tiny_recording(serial) if recording else None)
    ingest.store_run(conn, station, pushed)


@pytest.fixture
def conn(fleet_url):
    with psycopg.connect(fleet_url, autocommit=True) as c:
        for i in range(1, 6):
            _store(c, "line-1", i, f"SN-{i}", "IMU-A" if i != 5 else "IMU-B", days=i)
        _store(c, "line-1", 6, "SN-6", "IMU-A", days=6, recording=False)
        yield c


def _result(value: float) -> jobs.JobResult:
    return jobs.JobResult(values={"k": value}, errors={"kxx": value}, sigma={"kxx": 1e-7},
                          verdicts={"version": 1, "parameters": []}, passed=True,
                          result={"iterations": 3}, software_version="test",
                          parameters=[Parameter("kxx", value, 1e-7, "pass")])


def test_a_batch_takes_the_models_runs_with_raw_data(conn):
    batch = jobs.queue_batch(conn, model="IMU-A", since=T0 + timedelta(days=2))
    assert (batch.total, batch.without_recording) == (3, 1)  # runs 2-4; 6 has no recording
    p = jobs.progress(conn, batch.id)
    assert (p.total, p.queued, p.finished) == (3, 3, False)


def test_workers_never_take_the_same_job(fleet_url, conn):
    batch = jobs.queue_batch(conn, model="IMU-A", since=None)
    taken: list[int] = []
    lock = threading.Lock()

    def worker(name: str) -> None:
        with psycopg.connect(fleet_url) as c:
            while (job := jobs.claim(c, name, lease_s=30)) is not None:
                with lock:
                    taken.append(job.run_id)
                time.sleep(0.05)  # hold the job while the others claim
                assert jobs.complete(c, job, _result(1e-5)) is not None

    threads = [threading.Thread(target=worker, args=(f"w{i}",)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert sorted(taken) == sorted(set(taken)) and len(taken) == batch.total == 4
    p = jobs.progress(conn, batch.id)
    assert (p.done, p.finished) == (4, True)
    n_sets, n_trend = conn.execute(
        "SELECT (SELECT count(*) FROM coefficient_sets), (SELECT sum(n) FROM trend_daily "
        "WHERE source = %s)", (batch.id,)).fetchone()
    assert (n_sets, n_trend) == (4, 4)


def test_a_lost_workers_job_is_redone_once_and_counted_once(fleet_url, conn):
    jobs.queue_batch(conn, model="IMU-B", since=None)  # one job
    with psycopg.connect(fleet_url) as a, psycopg.connect(fleet_url) as b:
        lost = jobs.claim(a, "lost", lease_s=0.3)
        assert lost is not None and lost.attempt == 1
        assert jobs.claim(b, "other", lease_s=30) is None  # leased: not free
        time.sleep(0.5)  # the lease runs out: the worker is taken for dead
        redo = jobs.claim(b, "other", lease_s=30)
        assert redo is not None and (redo.id, redo.attempt) == (lost.id, 2)
        # The first worker comes back: its lease is gone and so is its right to store.
        assert not jobs.renew(a, lost)
        assert jobs.complete(a, lost, _result(1.0)) is None
        assert jobs.complete(b, redo, _result(2.0)) is not None
    rows = conn.execute("SELECT errors->>'kxx', job_id FROM coefficient_sets").fetchall()
    assert rows == [("2.0", redo.id)]


def test_a_job_whose_workers_keep_dying_is_given_up_with_the_reason(fleet_url, conn):
    batch = jobs.queue_batch(conn, model="IMU-B", since=None, max_attempts=2)
    with psycopg.connect(fleet_url) as c:
        for _ in range(2):
            assert jobs.claim(c, "dies", lease_s=0.1) is not None
            time.sleep(0.2)
        assert jobs.claim(c, "next", lease_s=30) is None
    p = jobs.progress(conn, batch.id)
    assert (p.failed, p.finished) == (1, True)
    [(_, reason)] = jobs.failures(conn, batch.id)
    assert "stopped without finishing it 2 times" in reason


def test_a_job_that_cannot_give_a_result_fails_for_good(conn):
    batch = jobs.queue_batch(conn, model="IMU-B", since=None)
    job = jobs.claim(conn, "w", lease_s=30)
    assert jobs.fail(conn, job, "the recording is damaged")
    assert jobs.claim(conn, "w", lease_s=30) is None
    assert jobs.failures(conn, batch.id) == [(job.run_id, "the recording is damaged")]
