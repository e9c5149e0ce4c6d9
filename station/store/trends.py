"""One parameter across runs: a unit's history of it, and its latest value per unit.

    points = unit_series(conn, unit_id, "kxx")     # every solved set of the unit, oldest first
    points = latest_per_unit(conn, "kxx")          # the newest solved set of each unit
    points = unit_series(conn, unit_id, "arw_x")   # a noise figure (NOISE_TRENDS), per run

Each point is the parameter's row of the verdict table stored with the set (value, sigma
and the limits the run was judged against, SI), so a trend draws the limits each run
actually had. Sets stored before verdicts were (no table) give their stored value and
sigma without limits.
"""

from __future__ import annotations

import json
import sqlite3
from dataclasses import dataclass

from station.config import NOISE_LIMITS, ConfigError, profile_from_dict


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


#: The noise figures a trend can follow (migration 0008's `noise_figures`), by trend name:
#: (figure of the result's `noise` object, axis, title, unit). Values are in that unit.
NOISE_TRENDS: dict[str, tuple[str, str, str, str]] = {
    f"{short}_{a}": (figure, a, f"{title}, {a} axis", unit)
    for short, figure, title, unit in (
        ("arw", "arw_deg_rt_h", "gyro angle random walk", "deg/√h"),
        ("vrw", "vrw_mps_rt_h", "velocity random walk", "m/s/√h"),
        ("gyro_bi", "gyro_bias_instability_deg_h", "gyro bias instability", "deg/h"),
        ("accel_bi", "accel_bias_instability_ug", "accelerometer bias instability", "µg"))
    for a in "xyz"}

_NOISE_SELECT = """
    SELECT nf.run_id, nf.unit_id, u.serial, r.started_at, r.outcome,
           json_extract(nf.figures, :path) AS value,
           (SELECT json_extract(c.value, '$.limit') FROM json_each(cs.verdicts, '$.checks') c
            WHERE json_extract(c.value, '$.name') = :check) AS max_abs,
           (SELECT json_extract(c.value, '$.verdict') FROM json_each(cs.verdicts, '$.checks') c
            WHERE json_extract(c.value, '$.name') = :check) AS verdict
    FROM noise_figures nf
    JOIN runs r ON r.id = nf.run_id
    JOIN units u ON u.id = nf.unit_id
    LEFT JOIN coefficient_sets cs ON cs.id = (SELECT max(id) FROM coefficient_sets
                                              WHERE run_id = nf.run_id AND kind = 'solved')
"""


def _noise_points(conn: sqlite3.Connection, name: str, where: str, verdicts: bool = True,
                  **params: object) -> list[TrendPoint]:
    """A noise figure's points: no sigma; the limit (one-sided) and verdict of the run's
    `noise.<figure>` check row, when its profile had one. `verdicts=False` (thousands of
    units): the limit from the run's profile version instead, no verdict."""
    figure, axis, _, _ = NOISE_TRENDS[name]
    if not verdicts:
        limits = _noise_limits_by_version(conn, figure)
        return [_noise_point(r, limits.get(r["lv"]), None) for r in conn.execute(
                "SELECT nf.run_id, nf.unit_id, u.serial, r.started_at, r.outcome,"
                " r.limits_version_id AS lv, json_extract(nf.figures, :path) AS value"
                " FROM noise_figures nf JOIN runs r ON r.id = nf.run_id"
                " JOIN units u ON u.id = nf.unit_id" + where
                + " ORDER BY r.started_at, nf.run_id", {"path": f"$.{figure}.{axis}"})]
    rows = conn.execute(_NOISE_SELECT + where + " ORDER BY r.started_at, nf.run_id",
                        {"path": f"$.{figure}.{axis}", "check": f"noise.{figure}", **params})
    return [_noise_point(r, None if r["max_abs"] is None else float(r["max_abs"]),
                         r["verdict"]) for r in rows]


def _noise_point(r: sqlite3.Row, max_abs: float | None, verdict: str | None) -> TrendPoint:
    """One run's noise figure as a trend point (no sigma; a one-sided limit)."""
    return TrendPoint(
        run_id=int(r["run_id"]), unit_id=int(r["unit_id"]), serial=r["serial"],
        started_at=r["started_at"], outcome=r["outcome"],
        value=None if r["value"] is None else float(r["value"]), sigma=None,
        max_abs=max_abs, max_sigma=None, verdict=verdict)


def unit_series(conn: sqlite3.Connection, unit_id: int, param: str) -> list[TrendPoint]:
    """Every solved set of the unit (every run with noise figures, for a NOISE_TRENDS
    name), oldest run first."""
    if param in NOISE_TRENDS:
        return _noise_points(conn, param, " WHERE nf.unit_id = :unit", unit=unit_id)
    return [_point(r) for r in conn.execute(
        _SELECT + " WHERE cs.unit_id = :unit AND cs.kind = 'solved'"
                  " ORDER BY r.started_at, cs.id",
        {"path": f"$.{param}", "name": param, "unit": unit_id})]


def latest_per_unit(conn: sqlite3.Connection, param: str, *,
                    verdicts: bool = True) -> list[TrendPoint]:
    """The newest solved set of each unit, oldest first.

    `verdicts=False` (for thousands of units) reads value and sigma from the set's columns
    and the limits from the run's profile version (what the judge applied to it),
    leaving `verdict` None: parsing every unit's whole verdict table costs about 70 us a
    set.
    """
    if param in NOISE_TRENDS:  # the newest run with noise figures of each unit
        return _noise_points(conn, param, " WHERE nf.run_id IN (SELECT max(run_id) FROM "
                             "noise_figures GROUP BY unit_id)", verdicts)
    where = (" WHERE cs.id IN (SELECT max(id) FROM coefficient_sets"
             "                 WHERE kind = 'solved' GROUP BY unit_id)")
    if verdicts:
        return [_point(r) for r in conn.execute(
            _SELECT + where + " ORDER BY r.started_at, cs.id",
            {"path": f"$.{param}", "name": param})]
    limits = _limits_by_version(conn, param)
    out = []
    for r in conn.execute(
            "SELECT cs.run_id, cs.unit_id, u.serial, r.started_at, r.outcome,"
            " r.limits_version_id AS lv, typeof(cs.verdicts) != 'null' AS judged,"
            " json_extract(cs.errors, :path) AS value, json_extract(cs.sigma, :path) AS sigma"
            " FROM coefficient_sets cs JOIN runs r ON r.id = cs.run_id"
            " JOIN units u ON u.id = cs.unit_id" + where + " ORDER BY r.started_at, cs.id",
            {"path": f"$.{param}"}):
        max_abs, max_sigma = limits.get(r["lv"], (None, None)) if r["judged"] else (None, None)
        out.append(TrendPoint(
            run_id=int(r["run_id"]), unit_id=int(r["unit_id"]), serial=r["serial"],
            started_at=r["started_at"], outcome=r["outcome"],
            value=None if r["value"] is None else float(r["value"]),
            sigma=None if r["sigma"] is None else float(r["sigma"]),
            max_abs=max_abs, max_sigma=max_sigma, verdict=None))
    return out


def _limits_by_version(conn: sqlite3.Connection,
                       param: str) -> dict[int | None, tuple[float | None, float | None]]:
    """{limits version id: (max_abs, max_sigma)} of `param` (SI): the limits the judge
    applied to every run of that profile version (station.verdict.judge with the profile
    stored as limits_versions.body). A version this software cannot read gives none."""
    out: dict[int | None, tuple[float | None, float | None]] = {}
    for r in conn.execute("SELECT id, body FROM limits_versions"):
        try:
            profile = profile_from_dict(json.loads(r["body"]), f"limits version {r['id']}")
        except (ConfigError, ValueError):
            continue
        lim = profile.limits.get(param)
        out[int(r["id"])] = (None, None) if lim is None else (lim.max_abs, lim.max_sigma)
    return out


def _noise_limits_by_version(conn: sqlite3.Connection, figure: str) -> dict[int, float]:
    """{limits version id: the [limits.noise] limit on `figure`} of the versions that set
    one (what the judge applied, station.verdict.NOISE_LIMITS)."""
    keys = [k for k, (f, *_) in NOISE_LIMITS.items() if f == figure]
    out: dict[int, float] = {}
    for r in conn.execute("SELECT id, body FROM limits_versions"):
        try:
            profile = profile_from_dict(json.loads(r["body"]), f"limits version {r['id']}")
        except (ConfigError, ValueError):
            continue
        for k in keys:
            if k in profile.noise_limits:
                out[int(r["id"])] = profile.noise_limits[k]
    return out

