"""Delivery of a station's runs to the fleet server, through the outbox and its pusher.

Every ended run (finished or aborted) gets one outbox row of destination `fleet`:
`queue_ended_runs` adds the missing ones before each delivery pass, so runs that ended
before the fleet was configured (or before this software) are back-filled by the first
`srt-station push` or `serve`, and a run is never queued twice (a unique index). The row's
payload is the run's full record, as GET /api/v1/runs/{id} serves it when it is queued.

A delivery POSTs multipart/form-data to `<fleet url>/ingest/v1/runs` with the push token:
`record` (the payload), `profile` (the profile body the run used, for re-processing on the
fleet), `recording` (the run's recording, the same bytes as the station's download, built
when sent) and `recording_sha256`. The fleet stores a run once per (station, run id) and
answers 200 for a repeat, so a re-delivery after a crash or lost answer stores nothing
twice. Back-off, retries and failure states are the outbox pusher's (station.mes.push);
401 and 403 are retried too (a wrong or revoked token is the station's configuration,
not this run's fault: the rows wait until it is fixed).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
from collections.abc import AsyncIterator
from typing import Any

from station.mes.push import OutboxPusher, OutgoingRequest, PushSettings, UndeliverableRow
from station.store import Database
from station.store import outbox as store

DESTINATION = "fleet"
INGEST_PATH = "/ingest/v1/runs"
RETRY_STATUSES = frozenset({401, 403, 408, 429})


def fleet_key(run_id: int) -> str:
    return f"fleet-run-{run_id}"


def queue_ended_runs(db: Database, limit: int | None = 200, *, after: int | None = None,
                     only: int | None = None) -> int:
    """Queue a fleet row for ended runs that have none (at most `limit`; None: all); how
    many were queued.

    Records are built on a reader connection and inserted in small write transactions,
    so a back-fill of thousands of runs never holds the writer for long (a calibration
    may be writing raw data). A run queued meanwhile by another process is skipped.
    `after`: only runs with a higher id; `only`: just that run.
    """
    from station.mes.records import run_record

    queued = 0
    left = limit
    while left is None or left > 0:
        n = 200 if left is None else min(left, 200)
        with db.read() as conn:
            ids = [int(r[0]) for r in conn.execute(
                "SELECT r.id FROM runs r WHERE r.status IN ('finished', 'aborted') AND NOT "
                "EXISTS (SELECT 1 FROM outbox o WHERE o.destination = 'fleet' AND "
                "o.run_id = r.id) AND r.id > ? AND (? IS NULL OR r.id = ?) "
                "ORDER BY r.id LIMIT ?", (after or 0, only, only, n))]
        if not ids:
            break
        for start in range(0, len(ids), 20):
            with db.read() as conn:
                records = [(i, run_record(conn, i)) for i in ids[start:start + 20]]
            with db.write() as conn:
                for run_id, record in records:
                    if record is None or conn.execute(
                            "SELECT 1 FROM outbox WHERE destination = 'fleet' AND run_id = ?",
                            (run_id,)).fetchone():
                        continue
                    store.enqueue(conn, run_id, record, fleet_key(run_id),
                                  destination=DESTINATION)
                    queued += 1
        if left is not None:
            left -= len(ids)
    return queued


class EndedRunSweep:
    """`queue_ended_runs` for a long-running pusher, without rereading a station's whole
    history on every pass: after one full sweep it looks only at runs it has not seen end
    (newer ids, and the ones that were still running), a few index probes per pass."""

    def __init__(self, db: Database) -> None:
        self.db = db
        self.seen_up_to: int | None = None  # every run up to this id was ended and queued...
        self.open: set[int] = set()  # ... but these, which had not ended yet

    def __call__(self) -> int:
        # Which runs are still open is read before queueing: a run that ends in between
        # is queued now and looked at once more next time, never missed.
        floor = self.seen_up_to or 0
        with self.db.read() as conn:
            top = int(conn.execute("SELECT coalesce(max(id), 0) FROM runs").fetchone()[0])
            still_open = {int(r[0]) for r in conn.execute(
                "SELECT id FROM runs WHERE status NOT IN ('finished', 'aborted') AND id <= ? "
                "AND (id > ? OR id IN (SELECT value FROM json_each(?)))",
                (top, floor, json.dumps(sorted(self.open))))}
        if self.seen_up_to is None:
            queued = queue_ended_runs(self.db, None)
        else:
            queued = sum(queue_ended_runs(self.db, None, only=i) for i in sorted(self.open))
            queued += queue_ended_runs(self.db, None, after=floor)
        self.open, self.seen_up_to = still_open, top
        return queued


def _recording_bytes(db: Database, run_id: int) -> bytes | None:
    """The run's recording, the bytes of the station's own download (GET /api/v1/runs/{id}/
    recording: the one reader, station.store.stored_run); None when the run has no complete
    raw data (aborted before a sequence completed)."""
    from station.recording import recording_to_bytes
    from station.store.stored_run import StoredRunDataError, StoredRunError, read_stored_run

    try:
        rec = read_stored_run(db, run_id).recording()
    except StoredRunDataError as e:
        raise UndeliverableRow(f"run {run_id}'s raw data are damaged: {e}") from e
    except StoredRunError:
        return None
    return recording_to_bytes(rec)


def ingest_url(fleet_url: str) -> str:
    return fleet_url.rstrip("/") + INGEST_PATH


def fleet_request(db: Database, fleet_url: str, token: str):  # -> Callable[[OutboxRow], ...]
    url = ingest_url(fleet_url)

    def request_for(row: store.OutboxRow) -> OutgoingRequest:
        if row.run_id is None:
            raise UndeliverableRow("the outbox row names no run")
        prof = db.query_one("SELECT profile FROM runs WHERE id = ?", (row.run_id,))
        if prof is None:
            raise UndeliverableRow(f"run {row.run_id} is no longer in the station database")
        files: dict[str, tuple[str, bytes, str]] = {
            "record": ("record.json", row.payload.encode("utf-8"), "application/json"),
            "profile": ("profile.json", str(prof[0]).encode("utf-8"), "application/json"),
        }
        data: dict[str, str] = {}
        recording = _recording_bytes(db, row.run_id)
        if recording is not None:
            files["recording"] = (f"run-{row.run_id}.npz", recording,
                                  "application/octet-stream")
            data["recording_sha256"] = hashlib.sha256(recording).hexdigest()
        return OutgoingRequest(url, {"Authorization": f"Bearer {token}"}, files=files,
                               data=data)

    return request_for


def fleet_settings(fleet_url: str, **settings: Any) -> PushSettings:
    # A recording of a full run is tens of MB: give the upload time.
    settings.setdefault("timeout_s", 120.0)
    return PushSettings(url=ingest_url(fleet_url), destination=DESTINATION, peer="fleet",
                        retry_statuses=RETRY_STATUSES, **settings)


def fleet_pusher(db: Database, fleet_url: str, token: str, **settings: Any) -> OutboxPusher:
    return OutboxPusher(db, fleet_settings(fleet_url, **settings),
                        request_for=fleet_request(db, fleet_url, token),
                        before_pass=EndedRunSweep(db))


@contextlib.asynccontextmanager
async def fleet_push(db: Database, fleet_url: str | None, token: str | None,
                     **settings: Any) -> AsyncIterator[OutboxPusher | None]:
    """Deliver to the fleet for the duration of the block when `fleet_url` is set."""
    if not fleet_url:
        yield None
        return
    if not token:
        raise ValueError("[fleet] url is set but token is not: create one with "
                         "`srt-station fleet token create STATION --scope push`")
    pusher = fleet_pusher(db, fleet_url, token, **settings)
    pusher.start()
    try:
        yield pusher
    finally:
        await pusher.stop()


def pending_count(db: Database) -> int:
    row = db.query_one("SELECT count(*) FROM outbox WHERE destination = ? AND "
                       "status = 'pending'", (DESTINATION,))
    return int(row[0]) if row else 0


def describe_payload(row: store.OutboxRow) -> str:
    try:
        rec = json.loads(row.payload)
        return f"run {row.run_id} ({rec.get('serial')}, {rec.get('outcome')})"
    except ValueError:
        return f"run {row.run_id}"


class FleetUnavailable(Exception):
    """The fleet could not say whether it holds a run's recording."""


def held_digest(fleet_url: str, token: str, run_id: int, *, timeout_s: float = 60.0
                ) -> str | None:
    """The SHA-256 of the recording of this station's run `run_id` that the fleet holds,
    made by the fleet from its stored bytes (GET /ingest/v1/runs/{id}/recording with the
    push token); None when it holds none. Raises FleetUnavailable otherwise."""
    import httpx

    url = f"{ingest_url(fleet_url)}/{run_id}/recording"
    try:
        resp = httpx.get(url, headers={"Authorization": f"Bearer {token}"},
                         timeout=timeout_s)
    except httpx.HTTPError as e:
        raise FleetUnavailable(f"the fleet {fleet_url} did not answer: {e}") from e
    if resp.status_code == 404:
        return None
    if resp.status_code != 200:
        raise FleetUnavailable(f"the fleet {fleet_url} answered {resp.status_code} for run "
                               f"{run_id}: {resp.text[:300]}")
    return str(resp.json()["sha256"])
