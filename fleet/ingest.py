"""Storing a run pushed by a station: once, idempotently, all in one transaction.

A push carries the run's full record (the station's GET /api/v1/runs/{id} document), the
profile body the run used and, when the run has raw data, its recording (the .npz bytes
with their sha256). The run's key is (station, the station's run id), where the station is
the NAME of the push token, never what the record claims:

- a new key: the run, its unit, profile, parameters and recording are stored together;
- the same key with the same content (a re-delivery after a lost answer, a restarted
  station, a second `push`): nothing is stored, and the answer is success;
- the same key with other content: refused (`IngestConflict`), nothing changes.

Every check comes before any write, in one transaction: a push that is refused (403, 409,
422) writes nothing at all, not even its station's time of last push. What a push may do
to a unit: add a run to it, and give it its model when no push has named one; a push
naming another model than the unit's is refused (`ModelConflict`), from whichever station
(the first push that named a model owns the label). An Idempotency-Key is one result's:
the same key on another run of the station is refused (409) as another body is.

A push is checked all through before it is stored (`parse_push`): sizes against the
largest real record, numbers PostgreSQL and the trend sums can hold, text
PostgreSQL can store, run times in a plausible range (fleet.db.parse_run_time), parameter
names of the model (station.srt.params): a malformed push is a 4xx problem, never a 500.

Content is the record and the recording: the same bytes (sha256, the fast path of every
re-delivery, whose payload the station's outbox keeps as it was queued), or a record that
differs only in its JSON formatting (compared in canonical form).
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from dataclasses import dataclass
from datetime import datetime
from typing import Any

import psycopg
from psycopg.types.json import Jsonb

from app.middleware.errors import Unprocessable
from fleet import storage
from fleet.db import parse_run_time
from fleet.parameters import Parameter, parameter_args, parameter_ctes
from station.recording import RecordingError, recording_from_bytes
from station.serials import serial_problem
from station.srt.params import PARAM_NAMES

#: Largest recording the fleet takes (PostgreSQL's bytea holds up to 1 GiB).
MAX_RECORDING_BYTES = 512 * 1024 * 1024
#: Largest record and profile: a full Table 1 run's record is about 83 kB (17 sequences,
#: 24 parameters), its profile a few kB; 12 times that is room for growth, not abuse.
MAX_RECORD_BYTES = 1024 * 1024
MAX_PROFILE_BYTES = 1024 * 1024
#: Largest magnitude of a number: squares and sums of squares (trends) stay finite.
MAX_MAGNITUDE = 1e100
_INT8 = (-(2**63), 2**63 - 1)
_INT4 = (-(2**31), 2**31 - 1)
_PARAM_NAMES = frozenset(PARAM_NAMES)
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


class ModelConflict(IngestError):
    status = 409
    kind = "model-conflict"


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
        if p["name"] not in _PARAM_NAMES:
            raise IngestError(f"coefficient_set parameter {p['name']!r} is not one of the "
                              f"model's parameters ({', '.join(PARAM_NAMES)})")
        if p["name"] in seen:
            raise IngestError(f"coefficient_set parameter {p['name']!r} is given twice")
        seen.add(p["name"])
        verdict = p.get("verdict")
        out.append(Parameter(p["name"], _number(p.get("value")), _number(p.get("sigma")),
                             verdict if isinstance(verdict, str) else None))
    passed = cset.get("passed")
    return (passed if isinstance(passed, bool) else None), tuple(out)


class _BadValue(ValueError):
    """A value of a part that the fleet cannot store or compute with (said of the part)."""


def _no_constant(name: str) -> Any:
    raise _BadValue(f"holds {name}, which is not a JSON number: numbers must be finite")


def _int(text: str) -> int:
    value = int(text)  # ValueError beyond 4300 digits: "not JSON"
    if not _INT8[0] <= value <= _INT8[1]:
        raise _BadValue(f"holds the integer {text[:40]}, beyond 64 bits")
    return value


# A float beyond MAX_MAGNITUDE has more than 100 digits or an exponent of 100 or more. A
# real record has none (floats are written with 17 digits and two-digit exponents), so it
# is walked value by value (`_check_numbers`) only when its text may hold one: a cheap
# look at the text with every digit read as 0.
_AS_ZEROS = str.maketrans("123456789", "000000000")


def _may_hold_a_huge_float(text: str) -> bool:
    zeros = text.translate(_AS_ZEROS)
    if "0" * 101 in zeros:
        return True
    for exponent in ("e000", "e+000", "E000", "E+000"):
        i = zeros.find(exponent)
        while i >= 0:  # in a number, or in a string (a sha256's "3e783")?
            start = i
            while start > 0 and zeros[start - 1] in "0.+-":
                start -= 1
            if start == 0 or zeros[start - 1] in ":,[ \t\r\n":
                return True
            i = zeros.find(exponent, i + 1)
    return False


def _check_numbers(doc: Any) -> None:
    """Every float of `doc` finite and at most MAX_MAGNITUDE (integers: `_int`)."""
    stack = [doc]
    while stack:
        value = stack.pop()
        if isinstance(value, dict):
            stack.extend(value.values())
        elif isinstance(value, list):
            stack.extend(value)
        elif isinstance(value, float) and (not math.isfinite(value)
                                           or abs(value) > MAX_MAGNITUDE):
            raise _BadValue(f"holds the number {value!r}: numbers must be finite and at "
                            f"most {MAX_MAGNITUDE:g} in magnitude")


# A \u0000 escape (not an escaped backslash before "u0000"), a \ud800-\udfff one.
_NUL_ESCAPE = re.compile(r"(?<!\\)(?:\\\\)*\\u0000")
_SURROGATE_ESCAPE = re.compile(r"\\u[dD][89a-fA-F]")


def _json_part(data: bytes, what: str, limit: int) -> tuple[str, Any]:
    """A part's text and its parsed JSON, every value one the fleet can store and compute
    with: integers of 64 bits, finite numbers of magnitude <= MAX_MAGNITUDE, text without
    NUL or lone surrogates (PostgreSQL's text holds neither); IngestError else."""
    if len(data) > limit:
        raise IngestError(f"the {what} is {len(data)} bytes, more than the fleet's limit of "
                          f"{limit} (a full run's record is about 83 kB)")
    try:
        text = data.decode("utf-8")
        doc = json.loads(text, parse_constant=_no_constant, parse_int=_int)
        if _may_hold_a_huge_float(text):
            _check_numbers(doc)
    except _BadValue as e:
        raise IngestError(f"the {what} {e}") from None
    except (UnicodeDecodeError, ValueError, RecursionError) as e:
        reason = "nested too deep" if isinstance(e, RecursionError) else str(e)
        raise IngestError(f"the {what} is not JSON: {reason}") from None
    # UTF-8 text holds neither NUL nor surrogates but as JSON escapes.
    if "\\u0000" in text and _NUL_ESCAPE.search(text):
        raise IngestError(f"the {what} holds a NUL character (\\u0000), which no text "
                          "field can store")
    if _SURROGATE_ESCAPE.search(text):  # surrogate escapes: pairs are characters
        try:
            json.dumps(doc, ensure_ascii=False).encode("utf-8")
        except UnicodeEncodeError:
            raise IngestError(f"the {what} holds a lone surrogate (\\ud800-\\udfff): not a "
                              "Unicode character") from None
    return text, doc


def _int_field(record: dict[str, Any], key: str, bounds: tuple[int, int],
               optional: bool = False) -> Any:
    value = _field(record, key, int, optional)
    if value is not None and not bounds[0] <= value <= bounds[1]:
        raise IngestError(f"record field {key!r} is {value}, beyond what the fleet stores "
                          f"({bounds[0]} to {bounds[1]})")
    return value


def parse_push(record_bytes: bytes, profile_bytes: bytes | None = None,
               recording: bytes | None = None,
               recording_sha256: str | None = None) -> PushedRun:
    """Validate the parts of a push; IngestError (422) names the first problem."""
    record_text, record = _json_part(record_bytes, "record", MAX_RECORD_BYTES)
    if not isinstance(record, dict):
        raise IngestError("the record must be a JSON object (the station's run record)")
    run_id = _int_field(record, "id", _INT8)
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
        started_at = parse_run_time(_field(record, "started_at", str),
                                    "record field 'started_at'")
        ended = _field(record, "ended_at", str, optional=True)
        ended_at = None if ended is None else parse_run_time(ended, "record field 'ended_at'")
    except ValueError as e:
        raise IngestError(str(e)) from None
    passed, params = _parameters(record)
    unit = record.get("unit") if isinstance(record.get("unit"), dict) else {}
    model = record.get("model", unit.get("model"))
    profile = None
    if profile_bytes is not None:
        _, profile = _json_part(profile_bytes, "profile", MAX_PROFILE_BYTES)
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
        profile_version=_int_field(profile_ref, "version", _INT4, optional=True),
        software_version=_field(record, "software_version", str),
        record_version=_int_field(record, "record_version", _INT4),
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


# The writes, in one statement once every check passed: the station, the unit (only read
# when it is known with a model, so two stations pushing one unit's runs at once do not
# wait for each other; a unit without one takes this push's), the profile, the run
# (nothing more when its key is taken), its parameters and trend sums, its recording. The
# unit's model comes back, to refuse a push that lost a race to a push of another model.
_STORE = """
WITH
station AS (
    INSERT INTO stations (name, last_push_at) VALUES (%(station)s, now())
    ON CONFLICT (name) DO UPDATE SET last_push_at = now() RETURNING id),
known AS (
    SELECT id, model FROM units WHERE serial = %(serial)s
    AND (model IS NOT NULL OR %(model)s::text IS NULL)),
made AS (
    INSERT INTO units (serial, model) SELECT %(serial)s, %(model)s
    WHERE NOT EXISTS (SELECT 1 FROM known)
    ON CONFLICT (serial) DO UPDATE SET model = coalesce(units.model, EXCLUDED.model)
    RETURNING id, model),
unit AS (SELECT id, model FROM known UNION ALL SELECT id, model FROM made),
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
SELECT (SELECT id FROM run), (SELECT model FROM unit)
"""


# What a push is checked against, in one round trip: its run if stored, the run of the
# station that has its Idempotency-Key, the unit's model.
_CHECK = """
SELECT (SELECT r.id FROM runs r WHERE r.station_id = s.id
        AND r.station_run_id = %(station_run_id)s),
       (SELECT r.station_run_id FROM runs r WHERE r.station_id = s.id
        AND r.idempotency_key = %(key)s AND r.station_run_id <> %(station_run_id)s LIMIT 1),
       (SELECT model FROM units WHERE serial = %(serial)s)
FROM (SELECT (SELECT id FROM stations WHERE name = %(station)s) AS id) s
"""


def _check(conn: psycopg.Connection, station: str, pushed: PushedRun,
           idempotency_key: str | None) -> int | None:
    """The fleet's id of this push's run if it is stored with the same content; None if
    it may be stored; IngestConflict if its key or Idempotency-Key is taken by other
    content, ModelConflict if its unit is another model. Reads only."""
    run_id, key_run, model = conn.execute(_CHECK, {
        "station": station, "station_run_id": pushed.station_run_id,
        "key": idempotency_key, "serial": pushed.serial}).fetchone()
    if run_id is not None:
        _check_same(conn, int(run_id), pushed, station)
        return int(run_id)
    if key_run is not None:
        raise IngestConflict(
            f"Idempotency-Key {idempotency_key!r} names run {key_run} of station "
            f"{station!r}, not run {pushed.station_run_id}: a key names one result; "
            "the fleet keeps the first and stores nothing of this push")
    if None not in (model, pushed.model) and model != pushed.model:
        raise ModelConflict(
            f"unit {pushed.serial!r} is model {model!r} in the fleet; station {station!r}'s "
            f"run {pushed.station_run_id} says {pushed.model!r}: the fleet keeps the model "
            "of the first push that named one and stores nothing of this push (check the "
            "unit's label and the station's product profile; relabelling a unit is a "
            "correction in the fleet's database)")
    return None


def store_run(conn: psycopg.Connection, station: str, pushed: PushedRun,
              idempotency_key: str | None = None) -> IngestResult:
    """Store `pushed` as a run of `station` (the push token's NAME), once, in one
    transaction whose checks come before its writes: a refused push writes nothing."""
    if pushed.claimed_station is not None and pushed.claimed_station != station:
        raise IngestForbidden(
            f"this push token belongs to station {station!r}; run {pushed.station_run_id} "
            f"is from station {pushed.claimed_station!r}: each station pushes with a token "
            "named after it (`srt-station fleet token create NAME --scope push`)")
    with conn.transaction():
        stored = _check(conn, station, pushed, idempotency_key)
        if stored is not None:
            return IngestResult(stored, station, pushed.station_run_id, False)
        run_id, model = conn.execute(_STORE, _store_args(station, pushed, idempotency_key)
                                     ).fetchone()
        # A push that committed meanwhile (the checks' snapshot did not see it) may have
        # given the unit another model or taken the run's key: then this push's writes are
        # rolled back with the transaction.
        if pushed.model is not None and model != pushed.model:
            raise ModelConflict(f"unit {pushed.serial!r} was given model {model!r} by another "
                                f"push at the same time as this one's {pushed.model!r}; "
                                "nothing of this push is stored")
        if run_id is not None:
            return IngestResult(int(run_id), station, pushed.station_run_id, True)
        stored = _check(conn, station, pushed, idempotency_key)
        assert stored is not None  # the run's key is taken: by this very run
        return IngestResult(stored, station, pushed.station_run_id, False)


def _store_args(station: str, pushed: PushedRun, idempotency_key: str | None
                ) -> dict[str, Any]:
    codec, packed = (None, None) if pushed.recording is None else \
        storage.pack_recording(pushed.recording)
    return {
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
