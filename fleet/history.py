"""The fleet's history behind the station's interface (station.history.RunHistory).

`FleetHistory(db)` answers the MES API's reads and the unit page's from PostgreSQL through
fleet.storage, in the very forms the station's history gives, so app/api/routes.py and
app/pages/units.py serve both. Ids are the
fleet's; each summary carries `station` and `station_run_id`, the run's id at its station.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import psycopg

from fleet import storage
from fleet.db import FleetDatabase, FleetDbError, parse_iso
from station.history import Direction, Missing, Recording, RunFilter, Unavailable, UnitRuns


class FleetHistory:
    def __init__(self, db: FleetDatabase) -> None:
        self.db = db

    @contextlib.contextmanager
    def connection(self) -> Iterator[psycopg.Connection]:
        try:
            with self.db.connection() as conn:
                yield conn
        except (FleetDbError, psycopg.OperationalError) as e:
            raise Unavailable(f"fleet database unavailable: {str(e).strip()}; retry later"
                              ) from e

    def list_runs(self, flt: RunFilter, *, direction: Direction,
                  after: tuple[str, int] | None, limit: int) -> list[dict[str, Any]]:
        key = None if after is None else (parse_iso(after[0], "the cursor's time"), after[1])
        with self.connection() as conn:
            runs = storage.list_runs(conn, flt, direction=direction, after=key,
                                     limit=limit)
        return [r.as_dict() for r in runs]

    def run_record(self, run_id: int) -> dict[str, Any] | None:
        with self.connection() as conn:
            found = storage.run_record(conn, run_id)
        return None if found is None else found.as_dict()

    def unit_history(self, serial: str) -> dict[str, Any] | None:
        with self.connection() as conn:
            history = storage.unit_history(conn, serial)
        return None if history is None else history.as_dict()

    def recording(self, run_id: int) -> Recording:
        with self.connection() as conn:
            rec = storage.recording(conn, run_id)
            exists = rec is not None or storage.run_exists(conn, run_id)
        if rec is None:
            raise Missing(f"run {run_id} has no recording in the fleet" if exists
                          else f"there is no run {run_id} in the fleet")
        return Recording(rec.data, f"fleet-run-{run_id}.npz")

    def unit_runs(self, serial: str) -> UnitRuns | None:
        with self.connection() as conn:
            found = storage.unit_runs(conn, serial)
        if found is None:
            return None
        unit, runs = found
        return UnitRuns(unit, runs, sorted({r["station"] for r in runs}))

    def unit_serial(self, unit_id: int) -> str | None:
        with self.connection() as conn:
            return storage.unit_serial(conn, unit_id)
