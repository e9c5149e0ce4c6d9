"""The re-processing queue in PostgreSQL: batches of jobs, claimed by any number of workers.

    batch = queue_batch(conn, model="IMU-A", since=t, profile=None)   # one job per run
    job = claim(conn, worker="host:1234", lease_s=60)     # None: nothing to do now
    renew(conn, job, lease_s=60)                           # while working: keep the lease
    complete(conn, job, result)                            # the new set, once; or
    fail(conn, job, "why")                                 # a result that cannot be had; or
    release(conn, job)                                     # stopping: queued again now
    progress(conn, batch.id)                               # counts by state

A claim takes the oldest open job with `FOR UPDATE SKIP LOCKED`, so workers on any number
of machines never wait for each other nor take the same job. The claim is a lease: a
worker renews it while it works; a job whose lease ran out (its worker was killed, its
machine lost) is claimed again, up to `max_attempts` claims, then failed with the reason.
Completing checks that the job is still this worker's, in the transaction that stores the
result, so a job redone after a lease ran out stores its result exactly once.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Any

import psycopg
from psycopg.types.json import Jsonb

from fleet.parameters import Parameter, store_parameters

DEFAULT_LEASE_S = 60.0
DEFAULT_MAX_ATTEMPTS = 3


@dataclass(frozen=True)
class Batch:
    id: int
    model: str | None
    since: datetime | None
    profile_sha256: str | None  # None: each run's own profile
    total: int
    without_recording: int  # runs that matched but have no raw data to re-process


@dataclass(frozen=True)
class Job:
    id: int
    batch_id: int
    run_id: int
    attempt: int  # this claim's number, 1 for the first
    worker: str
    profile_sha256: str | None  # the batch's profile, else the run's own


@dataclass(frozen=True)
class Progress:
    batch_id: int
    total: int
    queued: int
    running: int
    done: int
    failed: int

    @property
    def finished(self) -> bool:
        return self.done + self.failed >= self.total


@dataclass(frozen=True)
class JobResult:
    """A re-processed coefficient set (JSON values), judged by station.verdict."""

    values: dict[str, Any]
    errors: dict[str, Any]
    sigma: dict[str, Any]
    verdicts: dict[str, Any]
    passed: bool | None
    result: dict[str, Any]
    software_version: str
    parameters: list[Parameter]


def queue_batch(conn: psycopg.Connection, *, model: str | None, since: datetime | None,
                profile_sha256: str | None = None, created_by: str | None = None,
                max_attempts: int = DEFAULT_MAX_ATTEMPTS) -> Batch:
    """A batch of one job per stored run of `model` started at or after `since` that has a
    recording (the profile, when given, must already be in `profiles`); commits."""
    with conn.transaction():
        flt = ""
        params: list[Any] = []
        if model is not None:
            flt += " AND r.model = %s"
            params.append(model)
        if since is not None:
            flt += " AND r.started_at >= %s"
            params.append(since)
        missing = conn.execute(
            f"SELECT count(*) FROM runs r WHERE r.recording_sha256 IS NULL{flt}",
            params).fetchone()[0]
        batch_id = conn.execute(
            "INSERT INTO reprocess_batches (model, since, profile_sha256, created_by, total) "
            "VALUES (%s, %s, %s, %s, 0) RETURNING id",
            (model, since, profile_sha256, created_by)).fetchone()[0]
        total = conn.execute(
            f"INSERT INTO reprocess_jobs (batch_id, run_id, max_attempts) "
            f"SELECT %s, r.id, %s FROM runs r WHERE r.recording_sha256 IS NOT NULL{flt} "
            "ORDER BY r.id",
            [batch_id, max_attempts, *params]).rowcount
        conn.execute("UPDATE reprocess_batches SET total = %s WHERE id = %s", (total, batch_id))
    return Batch(int(batch_id), model, since, profile_sha256, int(total), int(missing))


def _give_up_on_lost_jobs(conn: psycopg.Connection) -> None:
    conn.execute(
        "UPDATE reprocess_jobs SET state = 'failed', finished_at = now(), lease_until = NULL, "
        "error = 'its worker stopped without finishing it ' || attempts || ' times "
        "(killed, or its machine lost); given up' "
        "WHERE state = 'running' AND lease_until < now() AND attempts >= max_attempts")


def claim(conn: psycopg.Connection, worker: str, lease_s: float = DEFAULT_LEASE_S
          ) -> Job | None:
    """The oldest open job, now leased to `worker` for `lease_s`; None if there is none."""
    with conn.transaction():
        _give_up_on_lost_jobs(conn)
        row = conn.execute(
            "WITH next AS (SELECT id FROM reprocess_jobs WHERE state = 'queued' OR "
            "(state = 'running' AND lease_until < now()) ORDER BY id LIMIT 1 "
            "FOR UPDATE SKIP LOCKED) "
            "UPDATE reprocess_jobs j SET state = 'running', attempts = j.attempts + 1, "
            "worker = %s, lease_until = now() + make_interval(secs => %s), "
            "started_at = now(), error = NULL FROM next, reprocess_batches b "
            "WHERE j.id = next.id AND b.id = j.batch_id "
            "RETURNING j.id, j.batch_id, j.run_id, j.attempts, b.profile_sha256",
            (worker, lease_s)).fetchone()
    if row is None:
        return None
    return Job(int(row[0]), int(row[1]), int(row[2]), int(row[3]), worker, row[4])


def renew(conn: psycopg.Connection, job: Job, lease_s: float = DEFAULT_LEASE_S) -> bool:
    """Extend the lease; False if the job is no longer this worker's (the lease ran out
    and another worker took it): stop, the other worker's result will count."""
    with conn.transaction():
        cur = conn.execute(
            "UPDATE reprocess_jobs SET lease_until = now() + make_interval(secs => %s) "
            "WHERE id = %s AND worker = %s AND attempts = %s AND state = 'running'",
            (lease_s, job.id, job.worker, job.attempt))
    return cur.rowcount == 1


def _release(conn: psycopg.Connection, job: Job, state: str, error: str | None) -> bool:
    cur = conn.execute(
        "UPDATE reprocess_jobs SET state = %s, finished_at = now(), lease_until = NULL, "
        "error = %s WHERE id = %s AND worker = %s AND attempts = %s AND state = 'running'",
        (state, error, job.id, job.worker, job.attempt))
    return cur.rowcount == 1


def complete(conn: psycopg.Connection, job: Job, result: JobResult) -> int | None:
    """Store the result beside the run's original and close the job, in one transaction;
    the new coefficient set's id, or None if the job was no longer this worker's."""
    with conn.transaction():
        if not _release(conn, job, "done", None):
            return None
        set_id = conn.execute(
            'INSERT INTO coefficient_sets (run_id, job_id, "values", errors, sigma, verdicts, '
            "passed, result, software_version) VALUES (%s, %s, %s, %s, %s, %s, %s, %s, %s) "
            "RETURNING id",
            (job.run_id, job.id, Jsonb(result.values), Jsonb(result.errors),
             Jsonb(result.sigma), Jsonb(result.verdicts), result.passed, Jsonb(result.result),
             result.software_version)).fetchone()[0]
        store_parameters(conn, job.run_id, result.parameters, set_id=int(set_id),
                         source=job.batch_id)
    return int(set_id)


def fail(conn: psycopg.Connection, job: Job, error: str) -> bool:
    """The job cannot give a result (damaged data, a fit that does not converge): failed
    for good, with the reason; False if it was no longer this worker's."""
    with conn.transaction():
        return _release(conn, job, "failed", error[:2000])


def release(conn: psycopg.Connection, job: Job) -> bool:
    """Hand a job back unfinished (the worker is stopping): queued again at once, this
    claim not counted. False if it was no longer this worker's."""
    with conn.transaction():
        cur = conn.execute(
            "UPDATE reprocess_jobs SET state = 'queued', attempts = attempts - 1, worker = NULL, "
            "lease_until = NULL, started_at = NULL WHERE id = %s AND worker = %s AND "
            "attempts = %s AND state = 'running'", (job.id, job.worker, job.attempt))
    return cur.rowcount == 1


def progress(conn: psycopg.Connection, batch_id: int) -> Progress:
    counts = dict(conn.execute(
        "SELECT state, count(*) FROM reprocess_jobs WHERE batch_id = %s GROUP BY state",
        (batch_id,)).fetchall())
    total = conn.execute("SELECT total FROM reprocess_batches WHERE id = %s",
                         (batch_id,)).fetchone()
    conn.commit()  # end the read transaction: the next look must see new states
    if total is None:
        raise ValueError(f"there is no re-processing batch {batch_id}")
    return Progress(batch_id, int(total[0]), counts.get("queued", 0), counts.get("running", 0),
                    counts.get("done", 0), counts.get("failed", 0))


def failures(conn: psycopg.Connection, batch_id: int, limit: int = 20
             ) -> list[tuple[int, str | None]]:
    """(run id, reason) of failed jobs of a batch."""
    rows = conn.execute("SELECT run_id, error FROM reprocess_jobs WHERE batch_id = %s AND "
                        "state = 'failed' ORDER BY id LIMIT %s", (batch_id, limit)).fetchall()
    conn.commit()
    return [(int(r[0]), r[1]) for r in rows]
