"""The history of runs as the MES API reads it: one interface, a station and a fleet behind it.

    history.list_runs(RunFilter(serial="SN-1"), direction="desc", after=None, limit=50)
    history.run_record(run_id)      # the run's record (formats.md section 6), or None
    history.unit_history(serial)    # a unit and its runs from every station, or None
    history.recording(run_id)       # the run's recording (.npz bytes)
    history.unit_runs(serial)       # the unit page's rows: the unit and its runs, merged

`app/api/routes.py` and the engineer's unit page (app/pages/units.py) are written
against `RunHistory` only, so the station
(`StationHistory`, its SQLite file through station.mes.records) and the fleet server
(`fleet.history.FleetHistory`, PostgreSQL through fleet.storage) serve one API with one
implementation of each endpoint. Every value is the API's JSON form (timestamps as
ISO-8601 UTC text with milliseconds and `Z`); a run's summary carries `station_run_id`,
its id at the station that ran it (on a station, its own id).

Failures are `HistoryError`s the API turns into problems: `Missing` (404), `Unreadable`
(500: stored data that cannot be read) and `Unavailable` (503: the database is down).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

from station.mes import records
from station.store import Database, queries
from station.store.listing import Direction, RunFilter
from station.store.recordings import recording_file
from station.store.runs import run_exists
from station.store.stored_run import StoredRunDataError, StoredRunError

__all__ = ["Direction", "HistoryError", "Missing", "Recording", "RunFilter", "RunHistory",
           "StationHistory", "Unavailable", "UnitRuns", "Unreadable"]

class HistoryError(Exception):
    """A read that cannot be answered; the message says why and what to do."""


class Missing(HistoryError):
    """The thing asked for does not exist (404)."""


class Unreadable(HistoryError):
    """Stored data exist but cannot be read (500)."""


class Unavailable(HistoryError):
    """The database cannot be reached now (503, retry later)."""


@dataclass(frozen=True)
class Recording:
    body: bytes
    filename: str


@dataclass(frozen=True)
class UnitRuns:
    """A unit's page: the unit (serial, model, created_at) and its runs newest first, each
    a row of station.store.queries.unit_runs (id, started_at, ended_at, operator,
    profile_name, profile_version, status, outcome, label, reasons, ...) with the
    `station` that ran it; `stations` are their names."""

    unit: dict[str, Any]
    runs: list[dict[str, Any]]
    stations: list[str]


class RunHistory(Protocol):
    """Reads of stored runs, in the API's JSON form."""

    def list_runs(self, flt: RunFilter, *, direction: Direction,
                  after: tuple[str, int] | None, limit: int) -> list[dict[str, Any]]:
        """Up to `limit` run summaries in keyset order strictly after `after` =
        (started_at text, id): `desc` newest first, `asc` oldest first."""
        ...

    def run_record(self, run_id: int) -> dict[str, Any] | None: ...

    def unit_history(self, serial: str) -> dict[str, Any] | None:
        """The unit, its runs newest first, the stations that ran it and the coefficient
        set in force."""
        ...

    def recording(self, run_id: int) -> Recording:
        """The run's recording; `Missing` naming why there is none."""
        ...

    def unit_runs(self, serial: str) -> UnitRuns | None: ...

    def unit_serial(self, unit_id: int) -> str | None:
        """The serial of the unit numbered `unit_id` (old numeric links), or None."""
        ...


class StationHistory:
    """The station's history: its SQLite database, through station.mes.records."""

    def __init__(self, db: Database) -> None:
        self.db = db

    def list_runs(self, flt: RunFilter, *, direction: Direction,
                  after: tuple[str, int] | None, limit: int) -> list[dict[str, Any]]:
        with self.db.read() as conn:
            rows = records.list_runs(conn, flt, direction=direction, after=after, limit=limit)
        return [_own(records.summary_from_row(r)) for r in rows]

    def run_record(self, run_id: int) -> dict[str, Any] | None:
        with self.db.read() as conn:
            record = records.run_record(conn, run_id)
        return None if record is None else _own(record)

    def unit_history(self, serial: str) -> dict[str, Any] | None:
        with self.db.read() as conn:
            history = records.unit_history(conn, serial)
        if history is None:
            return None
        runs = [_own(r) for r in history["runs"]]
        current = history["current_coefficient_set"]
        return {**history, "runs": runs,
                "stations": sorted({r["station"] for r in runs if r["station"]}),
                "current_run_id": None if current is None else current["run_id"]}

    def recording(self, run_id: int) -> Recording:
        with self.db.read() as conn:
            if not run_exists(conn, run_id):
                raise Missing(f"there is no run {run_id}")
        try:
            rec = recording_file(self.db, run_id)
        except StoredRunDataError as e:
            raise Unreadable(f"{e}; the station's engineer must look at the database") from e
        except StoredRunError as e:
            raise Missing(str(e)) from e
        return Recording(rec.body, f"run-{run_id}.npz")

    def unit_runs(self, serial: str) -> UnitRuns | None:
        with self.db.read() as conn:
            unit = queries.unit_by_serial(conn, serial)
            if unit is None:
                return None
            runs = queries.unit_runs(conn, unit["id"])
            names = dict(conn.execute(
                "SELECT r.id, s.name FROM runs r JOIN stations s ON s.id = r.station_id "
                "WHERE r.unit_id = ?", (unit["id"],)).fetchall())
        for r in runs:
            r["station"] = names.get(r["id"])
        return UnitRuns(unit, runs, sorted({n for n in names.values() if n}))

    def unit_serial(self, unit_id: int) -> str | None:
        with self.db.read() as conn:
            unit = queries.unit(conn, unit_id)
        return None if unit is None else unit["serial"]


def _own(summary: dict[str, Any]) -> dict[str, Any]:
    """A station's run is its own: its id at the station that ran it is its id."""
    return {**summary, "station_run_id": summary["id"]}
