"""A coefficient set's parameters as the fleet keeps them for trends: one write path.

`store_parameters` writes a set's per-run rows (run_parameters) and adds its values to the
daily sums a fleet trend reads (trend_daily), on the caller's transaction, so both always
agree with the set. Used by ingest (the station's own set, set_id 0, source 0) and by
re-processing (the new set, source = its batch).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import psycopg


@dataclass(frozen=True)
class Parameter:
    """One estimated parameter of a coefficient set (SI units)."""

    name: str
    value: float | None
    sigma: float | None
    verdict: str | None


def store_parameters(conn: psycopg.Connection, run_id: int, params: Sequence[Parameter], *,
                     set_id: int = 0, source: int = 0) -> None:
    if not params:
        return
    arrays = ([p.name for p in params], [p.value for p in params], [p.sigma for p in params],
              [p.verdict for p in params])
    conn.execute(
        "INSERT INTO run_parameters (run_id, set_id, param, started_at, station_id, unit_id, "
        "model, value, sigma, verdict) SELECT r.id, %s, t.p, r.started_at, r.station_id, "
        "r.unit_id, r.model, t.v, t.s, t.d FROM runs r, "
        "unnest(%s::text[], %s::float8[], %s::float8[], %s::text[]) AS t(p, v, s, d) "
        "WHERE r.id = %s", (set_id, *arrays, run_id))
    # Rows are taken in parameter order: two transactions adding to the same day of the
    # same station (a station's pushes and a re-processing batch) cannot deadlock.
    conn.execute(
        "INSERT INTO trend_daily AS d (param, source, day, station_id, model, n, sum, sumsq, "
        "min, max, n_sigma, sum_sigma) "
        "SELECT t.p, %s, (r.started_at AT TIME ZONE 'UTC')::date, r.station_id, "
        "coalesce(r.model, ''), 1, t.v, t.v * t.v, t.v, t.v, (t.s IS NOT NULL)::int, "
        "coalesce(t.s, 0) FROM runs r, unnest(%s::text[], %s::float8[], %s::float8[]) "
        "AS t(p, v, s) WHERE r.id = %s AND t.v IS NOT NULL ORDER BY t.p "
        "ON CONFLICT (param, source, day, station_id, model) DO UPDATE SET "
        "n = d.n + 1, sum = d.sum + EXCLUDED.sum, sumsq = d.sumsq + EXCLUDED.sumsq, "
        "min = least(d.min, EXCLUDED.min), max = greatest(d.max, EXCLUDED.max), "
        "n_sigma = d.n_sigma + EXCLUDED.n_sigma, sum_sigma = d.sum_sigma + EXCLUDED.sum_sigma",
        (source, *arrays[:3], run_id))
