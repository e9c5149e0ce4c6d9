"""A coefficient set's parameters as the fleet keeps them for trends: one write path.

A set's parameters go into two tables at once: per run (run_parameters: a unit's series,
a trend's points) and into the daily sums a fleet trend reads (trend_daily). Both are
written by the SQL of `parameter_ctes`, as part of the statement that stores the set, so
they always agree with it and cost no round trip of their own: ingest stores the station's
own set (set_id 0, source 0) in its one statement, re-processing a new set (its id, source
= its batch) with `store_parameters`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import psycopg


@dataclass(frozen=True)
class Parameter:
    """One estimated parameter of a coefficient set (SI units)."""

    name: str
    value: float | None
    sigma: float | None
    verdict: str | None


def parameter_args(params: Sequence[Parameter]) -> dict[str, Any]:
    """The named arguments `parameter_ctes` reads: %(p_names)s, %(p_values)s, ..."""
    return {"p_names": [p.name for p in params], "p_values": [p.value for p in params],
            "p_sigmas": [p.sigma for p in params], "p_verdicts": [p.verdict for p in params]}


def parameter_ctes(run: str, set_id: str, source: str) -> str:
    """Two data-modifying CTEs (`par`, `trend`) that store the parameters of
    `parameter_args` for the run of CTE `run` (columns id, station_id, unit_id, started_at,
    model: none when the run was not stored, then nothing is written). `set_id` and
    `source` are SQL expressions."""
    return f"""
    par AS (
        INSERT INTO run_parameters (run_id, set_id, param, started_at, station_id, unit_id,
                                    model, value, sigma, verdict)
        SELECT {run}.id, {set_id}, t.p, {run}.started_at, {run}.station_id, {run}.unit_id,
               {run}.model, t.v, t.s, t.d
        FROM {run}, unnest(%(p_names)s::text[], %(p_values)s::float8[],
                           %(p_sigmas)s::float8[], %(p_verdicts)s::text[]) AS t(p, v, s, d)),
    trend AS (
        -- In parameter order: two transactions adding to the same station's day (its
        -- pushes and a re-processing batch) take the rows in the same order.
        INSERT INTO trend_daily AS d (param, source, day, station_id, model, n, sum, sumsq,
                                      min, max, n_sigma, sum_sigma)
        SELECT t.p, {source}, ({run}.started_at AT TIME ZONE 'UTC')::date, {run}.station_id,
               coalesce({run}.model, ''), 1, t.v, t.v * t.v, t.v, t.v,
               (t.s IS NOT NULL)::int, coalesce(t.s, 0)
        FROM {run}, unnest(%(p_names)s::text[], %(p_values)s::float8[],
                           %(p_sigmas)s::float8[]) AS t(p, v, s)
        WHERE t.v IS NOT NULL ORDER BY t.p
        ON CONFLICT (param, source, day, station_id, model) DO UPDATE SET
            n = d.n + 1, sum = d.sum + EXCLUDED.sum, sumsq = d.sumsq + EXCLUDED.sumsq,
            min = least(d.min, EXCLUDED.min), max = greatest(d.max, EXCLUDED.max),
            n_sigma = d.n_sigma + EXCLUDED.n_sigma, sum_sigma = d.sum_sigma + EXCLUDED.sum_sigma)
    """


def store_parameters(conn: psycopg.Connection, run_id: int, params: Sequence[Parameter], *,
                     set_id: int, source: int) -> None:
    """Store a (re-processed) set's parameters for run `run_id` on the caller's transaction."""
    if not params:
        return
    conn.execute(
        "WITH run AS (SELECT id, station_id, unit_id, started_at, model FROM runs "
        "WHERE id = %(run_id)s), "
        + parameter_ctes("run", "%(set_id)s::bigint", "%(source)s::bigint")
        + " SELECT 1",
        {"run_id": run_id, "set_id": set_id, "source": source, **parameter_args(params)})
