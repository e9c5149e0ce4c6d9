"""One parameter across runs: a unit's history of it, and its latest value per unit.

    points = unit_series(conn, unit_id, "kxx")     # every solved set of the unit, oldest first
    points = latest_per_unit(conn, "kxx")          # the newest solved set of each unit

Each point is the parameter's row of the verdict table stored with the set (value, sigma
and the limits the run was judged against, SI), so a trend draws the limits each run
actually had. Sets stored before verdicts were (no table) give their stored value and
sigma without limits.
"""

from __future__ import annotations

import json
import sqlite3
from dataclasses import dataclass


@dataclass(frozen=True)
class TrendPoint:
    run_id: int
    unit_id: int
    serial: str
    started_at: str
    outcome: str | None
    value: float | None  # SI
    sigma: float | None
    max_abs: float | None  # the limits the run was judged against, SI; None: none
    max_sigma: float | None
    verdict: str | None  # the stored verdict of this parameter; None: no table


_SELECT = """
    SELECT cs.run_id, cs.unit_id, u.serial, r.started_at, r.outcome,
           json_extract(cs.errors, :path) AS value, json_extract(cs.sigma, :path) AS sigma,
           p.value AS row
    FROM coefficient_sets cs
    JOIN runs r ON r.id = cs.run_id
    JOIN units u ON u.id = cs.unit_id
    LEFT JOIN json_each(cs.verdicts, '$.parameters') p
           ON json_extract(p.value, '$.name') = :name
"""


def _point(r: sqlite3.Row) -> TrendPoint:
    row = json.loads(r["row"]) if r["row"] else {}

    def num(key: str, fallback: object = None) -> float | None:
        v = row.get(key, fallback)
        return None if v is None or isinstance(v, bool) else float(v)

    return TrendPoint(
        run_id=int(r["run_id"]), unit_id=int(r["unit_id"]), serial=r["serial"],
        started_at=r["started_at"], outcome=r["outcome"],
        value=num("value", r["value"]), sigma=num("sigma", r["sigma"]),
        max_abs=num("max_abs"), max_sigma=num("max_sigma"),
        verdict=row.get("verdict"))


def unit_series(conn: sqlite3.Connection, unit_id: int, param: str) -> list[TrendPoint]:
    """Every solved set of the unit, oldest run first."""
    return [_point(r) for r in conn.execute(
        _SELECT + " WHERE cs.unit_id = :unit AND cs.kind = 'solved'"
                  " ORDER BY r.started_at, cs.id",
        {"path": f"$.{param}", "name": param, "unit": unit_id})]


def latest_per_unit(conn: sqlite3.Connection, param: str) -> list[TrendPoint]:
    """The newest solved set of each unit, oldest first."""
    return [_point(r) for r in conn.execute(
        _SELECT + " WHERE cs.id IN (SELECT max(id) FROM coefficient_sets"
                  "                 WHERE kind = 'solved' GROUP BY unit_id)"
                  " ORDER BY r.started_at, cs.id",
        {"path": f"$.{param}", "name": param})]
