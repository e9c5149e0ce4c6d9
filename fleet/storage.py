"""Reads of the fleet's history, with typed results: the one place that queries them.

    list_runs(conn, RunFilter(serial="SN-1"), direction="desc", after=None, limit=50)
    run_record(conn, run_id)            # the record as the station pushed it, fleet ids
    recording(conn, run_id)             # the pushed .npz bytes and their sha256
    unit_history(conn, serial)          # every station's runs of one unit, merged
    unit_runs(conn, serial)             # the same for the unit page, in the page's rows
    trend(conn, "kxx", by="station", bucket="week")   # one parameter across the fleet

Route handlers and fleet/history.py (the station's storage interface, behind the API and
the engineer's pages) call these and never write SQL. Each query is shaped for an index of
migrations/fleet/0001 (keyset pages on (started_at, id), a unit's runs, the index-only
trend index), so pages cost the same with a million runs as with ten.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any, Literal, get_args

import psycopg
import zstandard
from psycopg import sql

from fleet.db import iso
from station.store.listing import Direction, RunFilter, page_sql

GroupBy = Literal["station", "model", "fleet"]
Bucket = Literal["day", "week", "month"]
BUCKETS: tuple[Bucket, ...] = get_args(Bucket)
GROUPS: tuple[GroupBy, ...] = get_args(GroupBy)

log = logging.getLogger(__name__)

# Runs whose start Python can hold (ingest refuses others, fleet.db.parse_run_time; a row
# written by hand may still have one): listings skip the others, which keeps their keyset
# pages whole, and say so in the log (`_log_damaged`). A range on started_at, so the
# listing indexes still serve it.
_READABLE_TEXT = ("r.started_at BETWEEN '0001-01-01 00:00:00+00' "
                  "AND '9999-12-31 23:59:59.999999+00'")
_READABLE = sql.SQL(_READABLE_TEXT)


def _log_damaged(conn: psycopg.Connection) -> None:
    """A log line naming runs that listings skip (two probes of the runs_started index)."""
    damaged = conn.execute(
        "SELECT id, started_at::text FROM runs WHERE started_at > "
        "'9999-12-31 23:59:59.999999+00' OR started_at < '0001-01-01 00:00:00+00' "
        "ORDER BY id LIMIT 10").fetchall()
    if damaged:
        log.warning("fleet database: run(s) %s have a started_at no reader can convert "
                    "(%s); listings skip them: correct or delete the rows",
                    ", ".join(str(i) for i, _ in damaged),
                    ", ".join(t for _, t in damaged))


@dataclass(frozen=True)
class RunSummary:
    """A run in a listing. `id` is the fleet's; `station_run_id` the station's own."""

    id: int
    station: str
    station_run_id: int
    serial: str
    model: str | None
    operator: str
    status: str
    outcome: str
    started_at: datetime
    ended_at: datetime | None
    profile_name: str
    profile_version: int | None
    software_version: str

    def as_dict(self) -> dict[str, Any]:
        """The station API's run summary (same fields and forms) plus `station_run_id`."""
        return {
            "id": self.id, "serial": self.serial, "model": self.model,
            "station": self.station, "station_run_id": self.station_run_id,
            "operator": self.operator, "status": self.status, "outcome": self.outcome,
            "started_at": iso(self.started_at), "ended_at": iso(self.ended_at),
            "profile": {"name": self.profile_name, "version": self.profile_version},
            "software_version": self.software_version,
        }


_SUMMARY = sql.SQL(
    "r.id, s.name, r.station_run_id, u.serial, r.model, r.operator, r.status, r.outcome, "
    "r.started_at, r.ended_at, r.profile_name, r.profile_version, r.software_version")
_FROM = sql.SQL("FROM runs r JOIN units u ON u.id = r.unit_id "
                "JOIN stations s ON s.id = r.station_id")


def _summary(row: tuple) -> RunSummary:
    return RunSummary(*row)


def list_runs(conn: psycopg.Connection, flt: RunFilter, *, direction: Direction,
              after: tuple[datetime, int] | None, limit: int) -> list[RunSummary]:
    """Up to `limit` runs in keyset order strictly after `after` = (started_at, id):
    `desc` newest first, `asc` oldest first (station.store.listing); runs whose start no
    reader can convert are skipped, and named in the log."""
    page, params = page_sql(flt, direction=direction, after=after, limit=limit,
                            placeholder="%s", time=lambda t: t,
                            always=_READABLE_TEXT)
    query = sql.SQL("SELECT {} {} {}").format(_SUMMARY, _FROM, sql.SQL(page))  # type: ignore[arg-type]
    rows = [_summary(r) for r in conn.execute(query, params).fetchall()]
    _log_damaged(conn)
    return rows


@dataclass(frozen=True)
class RunRecord:
    """A run's full record as its station pushed it, with the fleet's id and the station
    the fleet recorded (the push token's NAME); the station's own id is `station_run_id`."""

    summary: RunSummary
    record: dict[str, Any]
    profile: dict[str, Any] | None
    recording_sha256: str | None
    received_at: datetime

    def as_dict(self) -> dict[str, Any]:
        return {**self.record, "id": self.summary.id, "station": self.summary.station,
                "station_run_id": self.summary.station_run_id}


def run_record(conn: psycopg.Connection, run_id: int) -> RunRecord | None:
    row = conn.execute(
        sql.SQL("SELECT {}, r.record::text, p.body, r.recording_sha256, r.received_at {} "
                "LEFT JOIN profiles p ON p.sha256 = r.profile_sha256 WHERE r.id = %s"
                ).format(_SUMMARY, _FROM), (run_id,)).fetchone()
    if row is None:
        return None
    return RunRecord(_summary(row[:13]), json.loads(row[13]), row[14], row[15], row[16])


@dataclass(frozen=True)
class StoredRecording:
    run_id: int
    sha256: str
    data: bytes


#: How recordings are kept (migrations/fleet/0003): zstd over the pushed .npz, whose arrays
#: are deflated already, saves 5-6 % (level 3; higher levels gain < 0.1 %) and gives the
#: pushed bytes back exactly, whichever zlib the fleet has.
RECORDING_CODEC = "zstd"
_ZSTD_LEVEL = 3


def pack_recording(data: bytes) -> tuple[str, bytes]:
    """(codec, stored bytes) of a pushed recording."""
    return RECORDING_CODEC, zstandard.ZstdCompressor(level=_ZSTD_LEVEL).compress(data)


def unpack_recording(codec: str, stored: bytes, size: int) -> bytes:
    """The recording as pushed, from a `recordings` row's codec, data and size."""
    if codec == "identity":
        return bytes(stored)
    if codec == "zstd":
        data = zstandard.ZstdDecompressor().decompress(bytes(stored), max_output_size=size)
        if len(data) != size:
            raise ValueError(f"a stored recording gives {len(data)} bytes, not {size}")
        return data
    raise ValueError(f"recording codec {codec!r} is not known to this fleet software: "
                     "use the version that stored it")


def recording(conn: psycopg.Connection, run_id: int) -> StoredRecording | None:
    # Binary results: the bytes as they are, not as twice as many hex digits to decode.
    row = conn.execute("SELECT sha256, codec, data, size FROM recordings WHERE run_id = %s",
                       (run_id,), binary=True).fetchone()
    if row is None:
        return None
    return StoredRecording(run_id, row[0], unpack_recording(row[1], row[2], row[3]))


def station_recording(conn: psycopg.Connection, station: str,
                      station_run_id: int) -> StoredRecording | None:
    """The recording of run `station_run_id` of `station` (the station's own run id)."""
    row = conn.execute(
        "SELECT rec.run_id, rec.sha256, rec.codec, rec.data, rec.size FROM recordings rec "
        "JOIN runs r ON r.id = rec.run_id JOIN stations s ON s.id = r.station_id "
        "WHERE s.name = %s AND r.station_run_id = %s", (station, station_run_id),
        binary=True).fetchone()
    if row is None:
        return None
    return StoredRecording(int(row[0]), row[1], unpack_recording(row[2], row[3], row[4]))


def run_exists(conn: psycopg.Connection, run_id: int) -> bool:
    return conn.execute("SELECT 1 FROM runs WHERE id = %s", (run_id,)).fetchone() is not None


@dataclass(frozen=True)
class UnitHistory:
    """One unit across the fleet: every station's runs, newest first, and the coefficient
    set now in force (the newest run whose set passed its limits, whichever station)."""

    serial: str
    model: str | None
    created_at: datetime
    runs: list[RunSummary]
    current_coefficient_set: dict[str, Any] | None
    current_run_id: int | None

    @property
    def stations(self) -> list[str]:
        return sorted({r.station for r in self.runs})

    def as_dict(self) -> dict[str, Any]:
        return {"serial": self.serial, "model": self.model, "created_at": iso(self.created_at),
                "runs": [r.as_dict() for r in self.runs], "stations": self.stations,
                "current_coefficient_set": self.current_coefficient_set,
                "current_run_id": self.current_run_id}


def unit_history(conn: psycopg.Connection, serial: str) -> UnitHistory | None:
    with conn.transaction():  # one snapshot for the unit, its runs and its current set
        return _unit_history(conn, serial)


def _unit_history(conn: psycopg.Connection, serial: str) -> UnitHistory | None:
    unit = conn.execute("SELECT id, serial, model, created_at FROM units WHERE serial = %s",
                        (serial,)).fetchone()
    if unit is None:
        return None
    runs = [_summary(r) for r in conn.execute(
        sql.SQL("SELECT {} {} WHERE r.unit_id = %s AND {} "
                "ORDER BY r.started_at DESC, r.id DESC").format(_SUMMARY, _FROM, _READABLE),
        (unit[0],)).fetchall()]
    current = conn.execute(
        sql.SQL("SELECT r.id, r.record -> 'coefficient_set' FROM runs r WHERE r.unit_id = %s "
                "AND r.passed AND {} ORDER BY r.started_at DESC, r.id DESC LIMIT 1"
                ).format(_READABLE), (unit[0],)).fetchone()
    _log_damaged(conn)
    return UnitHistory(unit[1], unit[2], unit[3], runs,
                       None if current is None else current[1],
                       None if current is None else int(current[0]))


def unit_runs(conn: psycopg.Connection, serial: str
              ) -> tuple[dict[str, Any], list[dict[str, Any]]] | None:
    """The unit page's rows (station.history.UnitRuns): the unit and its runs from every
    station, newest first, in the station's page form (times as ISO text) with `station`
    and `station_run_id`. One read of the unit's runs by the runs_unit index."""
    unit = conn.execute("SELECT id, serial, model, created_at FROM units WHERE serial = %s",
                        (serial,)).fetchone()
    if unit is None:
        return None
    rows = conn.execute(sql.SQL(
        "SELECT r.id, s.name, r.station_run_id, r.operator, r.profile_name, "
        "r.profile_version, r.status, r.outcome, r.started_at, r.ended_at, "
        "r.software_version, (r.record -> 'reasons')::text FROM runs r "
        "JOIN stations s ON s.id = r.station_id WHERE r.unit_id = %s AND {} "
        "ORDER BY r.started_at DESC, r.id DESC").format(_READABLE), (unit[0],)).fetchall()
    _log_damaged(conn)
    runs = [{"id": r[0], "station": r[1], "station_run_id": r[2], "serial": unit[1],
             "model": unit[2], "operator": r[3], "profile_name": r[4],
             "profile_version": r[5], "status": r[6], "outcome": r[7], "label": r[7],
             "started_at": iso(r[8]), "ended_at": iso(r[9]), "software_version": r[10],
             "reasons": json.loads(r[11]) if r[11] else []} for r in rows]
    return ({"id": unit[0], "serial": unit[1], "model": unit[2], "created_at": iso(unit[3])},
            runs)


def unit_serial(conn: psycopg.Connection, unit_id: int) -> str | None:
    row = conn.execute("SELECT serial FROM units WHERE id = %s", (unit_id,)).fetchone()
    return None if row is None else row[0]


def stations(conn: psycopg.Connection) -> list[dict[str, Any]]:
    """Every station that has pushed, by name, with the time of its last push."""
    return [{"name": n, "last_push_at": iso(t)} for n, t in conn.execute(
        "SELECT name, last_push_at FROM stations ORDER BY name")]


# -- trends ------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrendPoint:
    """One time bucket of one group: statistics of the parameter's values (SI)."""

    start: datetime
    n: int
    mean: float | None
    std: float | None  # sample standard deviation; None for a single value
    min: float | None
    max: float | None
    mean_sigma: float | None  # the runs' own mean reported sigma


@dataclass(frozen=True)
class TrendSeries:
    group: str  # a station name, a model, or "fleet"
    points: list[TrendPoint]


@dataclass(frozen=True)
class Trend:
    param: str
    by: GroupBy
    bucket: Bucket
    series: list[TrendSeries]

    @property
    def n_runs(self) -> int:
        return sum(p.n for s in self.series for p in s.points)


_BUCKETS_SQL = {"day": sql.SQL("d.day"),
                "week": sql.SQL("d.day - ((extract(isodow FROM d.day))::int - 1)"),
                "month": sql.SQL("date_trunc('month', d.day)::date")}
_GROUPS_SQL = {"station": sql.SQL("d.station_id::text"), "model": sql.SQL("d.model"),
               "fleet": sql.SQL("''")}


def trend(conn: psycopg.Connection, param: str, *, by: GroupBy = "fleet",
          bucket: Bucket = "week", since: datetime | None = None,
          until: datetime | None = None, model: str | None = None,
          station: str | None = None, batch: int | None = None) -> Trend:
    """One parameter across the fleet per time bucket (UTC days; weeks from Monday) and
    per station, model or the whole fleet: the stations' own coefficient sets, or those
    of re-processing `batch`. Reads the daily sums (trend_daily), not the runs, so it
    costs the same for a year of runs as for a week. `since`/`until` are taken to whole
    UTC days (the day of `since` included, the day of `until` not)."""
    if bucket not in BUCKETS:
        raise ValueError(f"bucket must be one of {', '.join(BUCKETS)}, got {bucket!r}")
    if by not in GROUPS:
        raise ValueError(f"by must be one of {', '.join(GROUPS)}, got {by!r}")
    where = [sql.SQL("d.param = %s"), sql.SQL("d.source = %s")]
    params: list[Any] = [param, batch or 0]
    if since is not None:
        where.append(sql.SQL("d.day >= (%s AT TIME ZONE 'UTC')::date"))
        params.append(since)
    if until is not None:
        where.append(sql.SQL("d.day < (%s AT TIME ZONE 'UTC')::date"))
        params.append(until)
    if model is not None:
        where.append(sql.SQL("d.model = %s"))
        params.append(model)
    if station is not None:
        where.append(sql.SQL("d.station_id = (SELECT id FROM stations WHERE name = %s)"))
        params.append(station)
    query = sql.SQL(
        "SELECT {g} AS grp, {b} AS bucket, sum(d.n), sum(d.sum), sum(d.sumsq), min(d.min), "
        "max(d.max), sum(d.n_sigma), sum(d.sum_sigma) FROM trend_daily d WHERE {w} "
        "GROUP BY grp, bucket ORDER BY grp, bucket").format(
            g=_GROUPS_SQL[by], b=_BUCKETS_SQL[bucket], w=sql.SQL(" AND ").join(where))
    rows = conn.execute(query, params).fetchall()
    names: dict[str, str] = {}
    if by == "station":
        names = {str(i): n for i, n in conn.execute("SELECT id, name FROM stations")}
    series: dict[str, list[TrendPoint]] = {}
    for grp, day, n, total, total_sq, lo, hi, n_sigma, sum_sigma in rows:
        if day is None:  # a day no date can hold (fleet.db's loader logged it)
            continue
        n = int(n)
        mean = total / n
        # Sums of squares lose digits when the mean is far larger than the spread; the
        # errors trended here are centred near zero, where this is exact to ~1e-15.
        std = math.sqrt(max(0.0, (total_sq - total * total / n) / (n - 1))) if n > 1 else None
        label = (names.get(grp, grp) if by == "station" else
                 "fleet" if by == "fleet" else (grp or "(no model)"))
        start = datetime(day.year, day.month, day.day, tzinfo=UTC)
        series.setdefault(label, []).append(TrendPoint(
            start, n, mean, std, lo, hi, sum_sigma / n_sigma if n_sigma else None))
    return Trend(param, by, bucket, [TrendSeries(g, pts) for g, pts in sorted(series.items())])


@dataclass(frozen=True)
class SeriesPoint:
    """One run's value of a parameter (SI), for a unit's series."""

    run_id: int
    station: str
    started_at: datetime
    outcome: str
    value: float | None
    sigma: float | None


def unit_series(conn: psycopg.Connection, serial: str, param: str, set_id: int = 0
                ) -> list[SeriesPoint]:
    """A unit's value of `param` run by run, oldest first, from every station."""
    rows = conn.execute(sql.SQL(
        "SELECT r.id, s.name, r.started_at, r.outcome, p.value, p.sigma FROM runs r "
        "JOIN stations s ON s.id = r.station_id JOIN run_parameters p ON p.run_id = r.id "
        "AND p.set_id = %s AND p.param = %s "
        "WHERE r.unit_id = (SELECT id FROM units WHERE serial = %s) AND {} "
        "ORDER BY r.started_at, r.id").format(_READABLE), (set_id, param, serial)).fetchall()
    return [SeriesPoint(*r) for r in rows]
