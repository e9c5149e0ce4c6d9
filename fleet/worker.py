"""A re-processing worker (`srt-station fleet worker`): claim a job, solve, store, repeat.

Any number of workers, on any number of machines, share the queue in PostgreSQL
(fleet/jobs.py). A worker solves the run again from the recording its station pushed,
with the batch's profile or the run's own, by the station's pipeline
(station.srt.pipeline.process, with the profile's settings as station.runner.context
translates them) and judges the result with the station's one judge (station.verdict);
the new coefficient set is stored beside the run's original, never over it.

While it solves, a thread renews the job's lease; a worker that is killed stops renewing,
and its job is claimed again by another once the lease has run out. Ctrl-C or SIGTERM
hands the job back at once (it is queued again, the try not counted).
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import psycopg

from fleet import jobs, storage
from fleet.db import FleetDatabase
from fleet.parameters import Parameter

log = logging.getLogger(__name__)


class JobError(Exception):
    """The job's run cannot be re-processed (no usable raw data or profile, no solution):
    the job fails with this message."""


def default_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def _load(conn: psycopg.Connection, job: jobs.Job) -> tuple[bytes, dict[str, Any], str]:
    # Binary results: a recording comes as its bytes, not as twice as many hex digits.
    row = conn.execute(
        "SELECT rec.codec, rec.data, rec.size, coalesce(bp.body, rp.body), u.serial "
        "FROM runs r "
        "JOIN units u ON u.id = r.unit_id "
        "LEFT JOIN recordings rec ON rec.run_id = r.id "
        "LEFT JOIN profiles rp ON rp.sha256 = r.profile_sha256 "
        "LEFT JOIN profiles bp ON bp.sha256 = %s WHERE r.id = %s",
        (job.profile_sha256, job.run_id), binary=True).fetchone()
    if row is None:
        raise JobError(f"run {job.run_id} is not in the fleet")
    codec, data, size, profile, serial = row
    if data is None:
        raise JobError(f"run {job.run_id} has no recording to re-process")
    if profile is None:
        raise JobError(f"run {job.run_id} was pushed without its profile: queue the batch "
                       "with --profile FILE")
    return storage.unpack_recording(codec, data, size), profile, serial


def reprocess_recording(data: bytes, profile_body: dict[str, Any], where: str
                        ) -> jobs.JobResult:
    """Solve a recording again with a profile's settings and judge it (station.verdict)."""
    from station import __version__
    from station.config import ConfigError, profile_from_dict
    from station.recording import RecordingError, recording_from_bytes
    from station.srt.pipeline import SequenceData, process
    from station.srt.solver import SolveError

    try:
        rec = recording_from_bytes(data, f"{where}'s recording")
    except RecordingError as e:
        raise JobError(str(e)) from None
    try:
        profile = profile_from_dict(profile_body, f"{where}'s profile")
    except ConfigError as e:
        raise JobError(str(e)) from None
    # The station's one translation of a profile into settings, and its one judge.
    from station.runner.context import processing_options
    from station.verdict import judge

    sequences = [SequenceData(key=s.key, spec=s.spec, t=s.t, dtheta=s.dtheta, dv=s.dv,
                              start_window_s=s.start_window_s, end_window_s=s.end_window_s,
                              rate_dps=s.rate_dps) for s in rec.sequences]
    try:
        result = process(sequences, rec.site, processing_options(profile))
    except (SolveError, ValueError) as e:
        raise JobError(f"{where}: re-processing failed: {e}") from None
    table = judge(profile, result)
    summary = {k: getattr(result, k) for k in ("iterations", "converged", "residual_rms_mps2",
                                                "chi2", "dof", "p_value", "consistent")}
    summary["fixed"] = list(result.fixed)
    summary["gyro_bias_radps"] = result.gyro_bias_radps
    summary["profile"] = {"name": profile.name, "version": profile.version}
    summary["reasons"] = table.reasons
    return jobs.JobResult(
        values=result.coefficients.as_dict(), errors=dict(result.errors),
        sigma=dict(result.sigma), verdicts=table.as_dict(), passed=table.passed,
        result=_jsonable(summary), software_version=__version__,
        parameters=[Parameter(p.name, p.value, p.sigma, str(p.verdict))
                    for p in table.parameters])


def _jsonable(x: Any) -> Any:
    """Numpy scalars and non-finite floats made JSON-safe."""
    import math

    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if hasattr(x, "item"):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


@dataclass(frozen=True)
class Done:
    """What became of one claimed job."""

    job: jobs.Job
    state: str  # "done", "failed", "lost" (its lease ran out: another worker redoes it)
    detail: str
    seconds: float


class Worker:
    """Takes jobs from `db` until stopped. `run()` returns the jobs it finished."""

    def __init__(self, db: FleetDatabase, name: str | None = None, *,
                 lease_s: float = jobs.DEFAULT_LEASE_S, poll_s: float = 2.0,
                 on_done: Callable[[Done], object] | None = None) -> None:
        if lease_s <= 0 or poll_s <= 0:
            raise ValueError("lease_s and poll_s must be positive")
        self.db = db
        self.name = name or default_name()
        self.lease_s = lease_s
        self.poll_s = poll_s
        self.on_done = on_done
        self.stopping = threading.Event()

    def run(self, *, exit_when_idle: bool = False, max_jobs: int | None = None) -> list[Done]:
        """Work until stopped; `exit_when_idle`: until every job is done or failed."""
        done: list[Done] = []
        while not self.stopping.is_set() and (max_jobs is None or len(done) < max_jobs):
            try:
                outcome = self.run_one()
            except (psycopg.OperationalError, OSError) as e:
                # The database went away: whatever this worker held comes back to the
                # queue when its lease runs out. Wait and look again.
                log.warning("worker %s: fleet database error: %s; retrying", self.name, e)
                self.stopping.wait(self.poll_s)
                continue
            if outcome is None:
                if exit_when_idle and not self._jobs_open():
                    break
                self.stopping.wait(self.poll_s)
                continue
            done.append(outcome)
            if self.on_done is not None:
                self.on_done(outcome)
        return done

    def _jobs_open(self) -> bool:
        """Whether any job is still queued or running: a running one may be another
        worker's that died, to be claimed again once its lease runs out."""
        with self.db.connection() as conn:
            return bool(conn.execute("SELECT EXISTS (SELECT 1 FROM reprocess_jobs WHERE "
                                     "state IN ('queued', 'running'))").fetchone()[0])

    def run_one(self) -> Done | None:
        """Claim and finish one job; None when there is none to claim."""
        with self.db.connection() as conn:
            job = jobs.claim(conn, self.name, self.lease_s)
        if job is None:
            return None
        t0 = time.monotonic()
        lost = threading.Event()
        stop_renewing = threading.Event()
        renewer = threading.Thread(target=self._renew, args=(job, stop_renewing, lost),
                                   name=f"lease-{job.id}", daemon=True)
        renewer.start()
        try:
            try:
                with self.db.connection() as conn:
                    data, profile, serial = _load(conn, job)
                result = reprocess_recording(data, profile, f"run {job.run_id} ({serial})")
            except JobError as e:
                reason = str(e)
                return self._finish(job, t0, lambda c: jobs.fail(c, job, reason), "failed",
                                    reason)
            except (psycopg.OperationalError, OSError):
                raise
            except Exception as e:  # a defect: say so on the job, not only in a log
                log.exception("job %s (run %s) failed", job.id, job.run_id)
                msg = f"unexpected error {type(e).__name__}: {e}"
                return self._finish(job, t0, lambda c: jobs.fail(c, job, msg), "failed", msg)
            verdict = {True: "PASS", False: "FAIL", None: "not judged"}[result.passed]
            return self._finish(job, t0, lambda c: jobs.complete(c, job, result), "done",
                                verdict)
        except BaseException:
            # Ctrl-C, SIGTERM: hand the job back now rather than when the lease runs out.
            if not lost.is_set():
                with self.db.connection() as conn:
                    jobs.release(conn, job)
            raise
        finally:
            stop_renewing.set()
            renewer.join(5)

    def _finish(self, job: jobs.Job, t0: float, store: Callable[[Any], object], state: str,
                detail: str) -> Done:
        with self.db.connection() as conn:
            stored = store(conn)
        if not stored:
            state, detail = "lost", "its lease ran out before it finished: another worker redoes it"
        return Done(job, state, detail, time.monotonic() - t0)

    def _renew(self, job: jobs.Job, stop: threading.Event, lost: threading.Event) -> None:
        while not stop.wait(self.lease_s / 3.0):
            try:
                with self.db.connection() as conn:
                    if not jobs.renew(conn, job, self.lease_s):
                        lost.set()
                        return
            except Exception as e:  # keep trying: the lease is longer than the period
                log.warning("job %s: lease not renewed: %s", job.id, e)
