"""A page of runs in keyset order: the one filter and the one query of every run listing.

    where, params = page_sql(RunFilter(serial="SN-1"), direction="desc", after=None,
                             limit=50, placeholder="?", time=utc_text)
    conn.execute("SELECT ... FROM runs r ... " + where, params)

The MES API's listing on a station (station.mes.records) and on the fleet (fleet.storage,
PostgreSQL), and the station's own listing of runs (station.store.runs: the interrupted
runs, the runs still running) all page with `page_sql`: the same filters, the same keyset
on (started_at, id), the same order. The query it continues names the runs table `r`.
Each condition is shaped for an index ((started_at, id), a unit's runs by start time), so
a page costs the same wherever it is in a long history.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime
from typing import Any, Literal

Direction = Literal["desc", "asc"]


@dataclass(frozen=True)
class RunFilter:
    """Filters of a run listing; times aware datetimes."""

    since: datetime | None = None  # started_at >= since
    until: datetime | None = None  # started_at < until
    outcome: str | None = None
    serial: str | None = None
    station: str | None = None  # the station's name (a fleet holds several)
    status: str | None = None  # running, interrupted, finished, aborted


def page_sql(flt: RunFilter, *, direction: Direction, after: tuple[Any, int] | None,
             limit: int, placeholder: str, time: Callable[[datetime], Any],
             always: str | None = None) -> tuple[str, list[Any]]:
    """The WHERE (if any), ORDER BY and LIMIT of up to `limit` runs `r` strictly after
    `after` = (started_at, id) in the database's own form: `desc` newest first, `asc`
    oldest first. `placeholder` is the driver's (`?` or `%s`); `time` turns the filter's
    times into the database's form of started_at; `always` a condition of the database's
    own that every listing adds (the fleet's: a start its readers can convert)."""
    p = placeholder
    conditions: tuple[tuple[Any, str], ...] = (
        # A unit's runs through its index: the serial's id first, not a join filter.
        (flt.serial, f"r.unit_id = (SELECT id FROM units WHERE serial = {p})"),
        (flt.station, f"r.station_id = (SELECT id FROM stations WHERE name = {p})"),
        (None if flt.since is None else time(flt.since), f"r.started_at >= {p}"),
        (None if flt.until is None else time(flt.until), f"r.started_at < {p}"),
        (flt.outcome, f"r.outcome = {p}"),
        (flt.status, f"r.status = {p}"),
    )
    where = ([always] if always else []) + [cond for value, cond in conditions
                                            if value is not None]
    params = [value for value, _ in conditions if value is not None]
    if after is not None:
        op = "<" if direction == "desc" else ">"
        where.append(f"(r.started_at, r.id) {op} ({p}, {p})")
        params.extend(after)
    order = "DESC" if direction == "desc" else "ASC"
    params.append(limit)
    return ((f"WHERE {' AND '.join(where)} " if where else "")
            + f"ORDER BY r.started_at {order}, r.id {order} LIMIT {p}", params)
