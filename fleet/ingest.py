"""Storing a run pushed by a station: once, idempotently, all in one transaction.

A push carries the run's full record (the station's GET /api/v1/runs/{id} document), the
profile body the run used and, when the run has raw data, its recording (the .npz bytes
with their sha256). The run's key is (station, the station's run id), where the station is
the NAME of the push token, never what the record claims:

- a new key: the run, its unit, profile, parameters and recording are stored together;
- the same key with the same content (a re-delivery after a lost answer, a restarted
  station, a second `push`): nothing is stored, and the answer is success;
- the same key with other content: refused (`IngestConflict`), nothing changes.

Content is the record and the recording: the same bytes (sha256, the fast path of every
re-delivery, whose payload the station's outbox keeps as it was queued), or a record that
differs only in its JSON formatting (compared in canonical form).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from datetime import datetime
from typing import Any

import psycopg
from psycopg.types.json import Jsonb

from app.middleware.errors import Unprocessable
from fleet import storage
from fleet.db import parse_iso
from fleet.parameters import Parameter, parameter_args, parameter_ctes
from station.recording import RecordingError, recording_from_bytes
from station.serials import serial_problem

#: Largest recording the fleet takes (PostgreSQL's bytea holds up to 1 GiB).
MAX_RECORDING_BYTES = 512 * 1024 * 1024
_ENDED = ("finished", "aborted")
_OUTCOMES = ("PASS", "FAIL", "ABORTED")


class IngestError(Unprocessable):
    """A push the fleet refuses, answered as a problem of its kind (422 by default)."""

    kind = "invalid-push"
    title = "Push refused"


class IngestForbidden(IngestError):
    status = 403
    kind = "wrong-station"


class IngestConflict(IngestError):
    status = 409
    kind = "conflicting-push"


def canonical_sha256(doc: Any) -> str:
    text = json.dumps(doc, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


@dataclass(frozen=True)
class PushedRun:
    """A validated push. Times are aware datetimes; `record` is the parsed record."""

    record: dict[str, Any]
    record_text: str
    record_sha256: str
    station_run_id: int
    serial: str
    model: str | None
    status: str
    outcome: str
    operator: str
    started_at: datetime
    ended_at: datetime | None
    profile_name: str
    profile_version: int | None
    software_version: str
    record_version: int
    passed: bool | None
    parameters: tuple[Parameter, ...]
    claimed_station: str | None
    profile: dict[str, Any] | None
    profile_sha256: str | None
    recording: bytes | None
    recording_sha256: str | None


@dataclass(frozen=True)
class IngestResult:
    run_id: int  # the fleet's id of the run
    station: str
    station_run_id: int
    created: bool  # False: the same run was already stored

    def as_dict(self) -> dict[str, Any]:
        return {"id": self.run_id, "station": self.station,
                "station_run_id": self.station_run_id,
                "stored": "new" if self.created else "already stored"}


def _field(record: dict[str, Any], key: str, kind: type | tuple[type, ...],
           optional: bool = False) -> Any:
    value = record.get(key)
    if value is None and optional:
        return None
    if not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool):
        want = kind.__name__ if isinstance(kind, type) else "/".join(k.__name__ for k in kind)
        raise IngestError(f"record field {key!r} must be a {want}, got {value!r}")
    return value


def _number(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    return float(v) if math.isfinite(float(v)) else None


def _parameters(record: dict[str, Any]) -> tuple[bool | None, tuple[Parameter, ...]]:
    cset = record.get("coefficient_set")
    if cset is None:
        return None, ()
    if not isinstance(cset, dict) or not isinstance(cset.get("parameters"), list):
        raise IngestError("record field 'coefficient_set' must hold a 'parameters' list")
    out = []
    seen: set[str] = set()
    for p in cset["parameters"]:
        if not isinstance(p, dict) or not isinstance(p.get("name"), str):
            raise IngestError("each coefficient_set parameter needs a 'name'")
        if p["name"] in seen:
            raise IngestError(f"coefficient_set parameter {p['name']!r} is given twice")
        seen.add(p["name"])
        verdict = p.get("verdict")
        out.append(Parameter(p["name"], _number(p.get("value")), _number(p.get("sigma")),
                             verdict if isinstance(verdict, str) else None))
    passed = cset.get("passed")
    return (passed if isinstance(passed, bool) else None), tuple(out)


def parse_push(record_bytes: bytes, profile_bytes: bytes | None = None,
               recording: bytes | None = None,
               recording_sha256: str | None = None) -> PushedRun:
    """Validate the parts of a push; IngestError (422) names the first problem."""
    try:
        record_text = record_bytes.decode("utf-8")
        record = json.loads(record_text)
    except (UnicodeDecodeError, ValueError) as e:
        raise IngestError(f"the record is not JSON: {e}") from None
    if not isinstance(record, dict):
        raise IngestError("the record must be a JSON object (the station's run record)")
    run_id = _field(record, "id", int)
    if run_id < 1:
        raise IngestError(f"record field 'id' must be a positive run id, got {run_id}")
    serial = _field(record, "serial", str).strip()
    if problem := serial_problem(serial):
        raise IngestError(f"record field 'serial': {problem}")
    status = _field(record, "status", str)
    if status not in _ENDED:
        raise IngestError(f"run {run_id} has status {status!r}: only ended runs "
                          f"({' or '.join(_ENDED)}) are pushed")
    outcome = _field(record, "outcome", str)
    if outcome not in _OUTCOMES:
        raise IngestError(f"record field 'outcome' must be one of {', '.join(_OUTCOMES)}, "
                          f"got {outcome!r}")
    profile_ref = _field(record, "profile", dict)
    try:
        started_at = parse_iso(_field(record, "started_at", str), "record field 'started_at'")
        ended = _field(record, "ended_at", str, optional=True)
        ended_at = None if ended is None else parse_iso(ended, "record field 'ended_at'")
    except ValueError as e:
        raise IngestError(str(e)) from None
    passed, params = _parameters(record)
    unit = record.get("unit") if isinstance(record.get("unit"), dict) else {}
    model = record.get("model", unit.get("model"))
    profile = None
    if profile_bytes is not None:
        try:
            profile = json.loads(profile_bytes.decode("utf-8"))
        except (UnicodeDecodeError, ValueError) as e:
            raise IngestError(f"the profile is not JSON: {e}") from None
        if not isinstance(profile, dict):
            raise IngestError("the profile must be a JSON object (the run's profile body)")
    rec_sha = None
    if recording is not None:
        rec_sha = _check_recording(recording, recording_sha256, serial, run_id)
    return PushedRun(
        record=record, record_text=record_text,
        record_sha256=hashlib.sha256(record_bytes).hexdigest(),
        station_run_id=run_id, serial=serial,
        model=model if isinstance(model, str) and model else None,
        status=status, outcome=outcome, operator=_field(record, "operator", str),
        started_at=started_at, ended_at=ended_at,
        profile_name=_field(profile_ref, "name", str),
        profile_version=_field(profile_ref, "version", int, optional=True),
        software_version=_field(record, "software_version", str),
        record_version=_field(record, "record_version", int),
        passed=passed, parameters=params,
        claimed_station=_field(record, "station", str, optional=True),
        profile=profile, profile_sha256=None if profile is None else canonical_sha256(profile),
        recording=recording, recording_sha256=rec_sha,
    )


def _check_recording(data: bytes, claimed: str | None, serial: str, run_id: int) -> str:
    if not data:
        raise IngestError(f"run {run_id}: the recording part is empty")
    if len(data) > MAX_RECORDING_BYTES:
        raise IngestError(f"run {run_id}: the recording is {len(data)} bytes, more than the "
                          f"fleet's limit of {MAX_RECORDING_BYTES}")
    sha = hashlib.sha256(data).hexdigest()
    if claimed is not None and claimed.lower() != sha:
        raise IngestError(f"run {run_id}: the recording's sha256 is {sha}, not {claimed} as "
                          "sent: it was damaged on the way; the station will send it again")
    try:
        rec = recording_from_bytes(data, f"run {run_id}'s recording")
    except RecordingError as e:
        raise IngestError(str(e)) from None
    if rec.serial != serial:
        raise IngestError(f"run {run_id}: the recording is of unit {rec.serial!r}, the record "
                          f"of {serial!r}")
    return sha


def _check_same(conn: psycopg.Connection, run_id: int, pushed: PushedRun,
                station: str) -> None:
    """Nothing if run `run_id` (stored) has the content of `pushed`; else IngestConflict."""
    rec_sha, recording_sha, text = conn.execute(
        "SELECT record_sha256, recording_sha256, CASE WHEN record_sha256 = %s THEN NULL "
        "ELSE record::text END FROM runs WHERE id = %s",
        (pushed.record_sha256, run_id)).fetchone()
    same_record = rec_sha == pushed.record_sha256 or (
        canonical_sha256(json.loads(text)) == canonical_sha256(pushed.record))
    if same_record and recording_sha == pushed.recording_sha256:
        return
    what = "record" if not same_record else "recording"
    raise IngestConflict(
        f"station {station!r} already pushed its run {pushed.station_run_id} with another "
        f"{what}; the fleet keeps the first and refuses the change (was this station's "
        "database replaced? a new database must have a new station name and push token)")


# One statement, one round trip, atomic on its own: the station, the unit (only read when
# it is known with this model, so two stations pushing one unit's runs at once do not wait
# for each other), the profile, the run (nothing more when its key is taken), its
# parameters and trend sums, its recording.
_STORE = """
WITH
station AS (
    INSERT INTO stations (name, last_push_at) VALUES (%(station)s, now())
    ON CONFLICT (name) DO UPDATE SET last_push_at = now() RETURNING id),
known AS (
    SELECT id FROM units WHERE serial = %(serial)s
    AND (%(model)s::text IS NULL OR model = %(model)s)),
made AS (
    INSERT INTO units (serial, model) SELECT %(serial)s, %(model)s
    WHERE NOT EXISTS (SELECT 1 FROM known)
    ON CONFLICT (serial) DO UPDATE SET model = coalesce(EXCLUDED.model, units.model)
    RETURNING id),
unit AS (SELECT id FROM known UNION ALL SELECT id FROM made),
profile AS (
    INSERT INTO profiles (sha256, name, body)
    SELECT %(profile_sha256)s, %(profile_name)s, %(profile)s
    WHERE %(profile_sha256)s::text IS NOT NULL
    ON CONFLICT (sha256) DO NOTHING),
run AS (
    INSERT INTO runs (station_id, station_run_id, unit_id, model, status, outcome, operator,
                      started_at, ended_at, profile_name, profile_version, profile_sha256,
                      software_version, record_version, passed, record, record_sha256,
                      recording_sha256, idempotency_key)
    SELECT station.id, %(station_run_id)s, unit.id, %(model)s, %(status)s, %(outcome)s,
           %(operator)s, %(started_at)s, %(ended_at)s, %(profile_name)s, %(profile_version)s,
           %(profile_sha256)s, %(software_version)s, %(record_version)s, %(passed)s,
           %(record)s::json, %(record_sha256)s, %(recording_sha256)s, %(idempotency_key)s
    FROM station, unit
    ON CONFLICT (station_id, station_run_id) DO NOTHING
    RETURNING id, station_id, unit_id, started_at, model),
""" + parameter_ctes("run", "0", "0") + """,
recording AS (
    INSERT INTO recordings (run_id, sha256, size, codec, data)
    SELECT run.id, %(recording_sha256)s, %(recording_size)s, %(recording_codec)s,
           %(recording)s FROM run
    WHERE %(recording)s::bytea IS NOT NULL)
SELECT station.id, (SELECT id FROM run) FROM station
"""


def store_run(conn: psycopg.Connection, station: str, pushed: PushedRun,
              idempotency_key: str | None = None) -> IngestResult:
    """Store `pushed` as a run of `station` (the push token's NAME), once. One statement:
    on an autocommit connection (the pool's) it commits by itself."""
    if pushed.claimed_station is not None and pushed.claimed_station != station:
        raise IngestForbidden(
            f"this push token belongs to station {station!r}; run {pushed.station_run_id} "
            f"is from station {pushed.claimed_station!r}: each station pushes with a token "
            "named after it (`srt-station fleet token create NAME --scope push`)")
    codec, packed = (None, None) if pushed.recording is None else \
        storage.pack_recording(pushed.recording)
    args = {
        "station": station, "serial": pushed.serial, "model": pushed.model,
        "profile_sha256": pushed.profile_sha256, "profile_name": pushed.profile_name,
        "profile": None if pushed.profile is None else Jsonb(pushed.profile),
        "station_run_id": pushed.station_run_id, "status": pushed.status,
        "outcome": pushed.outcome, "operator": pushed.operator,
        "started_at": pushed.started_at, "ended_at": pushed.ended_at,
        "profile_version": pushed.profile_version,
        "software_version": pushed.software_version, "record_version": pushed.record_version,
        "passed": pushed.passed, "record": pushed.record_text,
        "record_sha256": pushed.record_sha256, "recording_sha256": pushed.recording_sha256,
        "recording_size": None if pushed.recording is None else len(pushed.recording),
        "recording_codec": codec, "recording": packed, "idempotency_key": idempotency_key,
        **parameter_args(pushed.parameters),
    }
    station_id, run_id = conn.execute(_STORE, args).fetchone()
    if run_id is not None:
        return IngestResult(int(run_id), station, pushed.station_run_id, True)
    # The key is taken: a repeat (a re-delivery, or the same push twice at once, whose
    # other statement stored it first) or a conflicting change.
    found = conn.execute("SELECT id FROM runs WHERE station_id = %s AND station_run_id = %s",
                         (station_id, pushed.station_run_id)).fetchone()
    _check_same(conn, int(found[0]), pushed, station)
    return IngestResult(int(found[0]), station, pushed.station_run_id, False)
