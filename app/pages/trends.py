"""/trends: one coefficient across the runs of a unit, and its spread across units."""

from __future__ import annotations

import sqlite3

import numpy as np
from fastapi import APIRouter, Request
from fastapi.responses import Response

from app.auth import Engineer, database
from app.errors import BadRequest, NotFound
from app.ids import QueryId
from station.srt.params import GROUP_OF, PARAM_NAMES
from station.store import queries

router = APIRouter(include_in_schema=False)

N_BINS = 30
OUTLIER_Z = 3.0


def unit_series(conn: sqlite3.Connection, unit_id: int, param: str) -> list[dict]:
    path = f"$.{param}"
    return [dict(r) for r in conn.execute(
        "SELECT cs.run_id, r.started_at, r.outcome, json_extract(cs.errors, ?) AS value,"
        " json_extract(cs.sigma, ?) AS sigma FROM coefficient_sets cs"
        " JOIN runs r ON r.id = cs.run_id"
        " WHERE cs.unit_id = ? AND cs.kind = 'solved' ORDER BY r.started_at, cs.id",
        (path, path, unit_id))]


def latest_per_unit(conn: sqlite3.Connection, param: str) -> list[dict]:
    return [dict(r) for r in conn.execute(
        "SELECT cs.unit_id, u.serial, cs.run_id, json_extract(cs.errors, ?) AS value"
        " FROM coefficient_sets cs JOIN units u ON u.id = cs.unit_id"
        " WHERE cs.id IN (SELECT max(id) FROM coefficient_sets WHERE kind = 'solved'"
        "                 GROUP BY unit_id)",
        (f"$.{param}",))]


@router.get("/trends")
def trends(
    request: Request, user: Engineer, param: str = "kxx", unit_id: QueryId = None,
    serial: str = "",
) -> Response:
    if param not in GROUP_OF:
        raise BadRequest(f"param must be one of {' '.join(PARAM_NAMES)}, got {param!r}")
    g = GROUP_OF[param]
    scale = g.display_scale
    with database(request).read() as conn:
        unit = None
        if serial.strip():
            unit = queries.unit_by_serial(conn, serial.strip())
            if unit is None:
                raise NotFound(f"There is no unit with serial {serial.strip()!r}.")
        elif unit_id is not None:
            unit = queries.unit(conn, unit_id)
            if unit is None:
                raise NotFound(f"There is no unit {unit_id}.")
        series = unit_series(conn, unit["id"], param) if unit else []
        spread = latest_per_unit(conn, param)

    unit_chart = None
    if series:
        vals = [None if s["value"] is None else s["value"] / scale for s in series]
        sig = [None if s["sigma"] is None else s["sigma"] / scale for s in series]
        upper = [None if v is None or s is None else v + s for v, s in zip(vals, sig, strict=True)]
        lower = [None if v is None or s is None else v - s for v, s in zip(vals, sig, strict=True)]
        unit_chart = {
            "title": f"{param} of {unit['serial']} by run ({g.display_unit}), ±1 sigma",
            "x_label": "run #", "y_label": g.display_unit,
            "series": [{"label": param, "color": "#1f77b4", "points": True},
                       {"label": "+1σ", "color": "#aaa"}, {"label": "-1σ", "color": "#aaa"}],
            "data": [list(range(1, len(series) + 1)), vals, upper, lower],
        }

    values = np.array([s["value"] for s in spread if s["value"] is not None], dtype=float) / scale
    hist_chart, outliers, stats = None, [], None
    if len(values):
        mean, std = float(values.mean()), float(values.std())
        stats = {"n": len(values), "mean": mean, "std": std,
                 "min": float(values.min()), "max": float(values.max())}
        counts, edges = np.histogram(values, bins=min(N_BINS, max(1, len(values))))
        centers = ((edges[:-1] + edges[1:]) / 2).tolist()
        hist_chart = {
            "title": f"{param} across {len(values)} units (latest solved set, {g.display_unit})",
            "x_label": g.display_unit, "y_label": "units",
            "series": [{"label": "units", "color": "#9467bd", "bars": True}],
            "data": [centers, counts.tolist()],
        }
        if std > 0:
            outliers = sorted(
                (s | {"z": (s["value"] / scale - mean) / std} for s in spread
                 if s["value"] is not None and abs(s["value"] / scale - mean) > OUTLIER_Z * std),
                key=lambda s: -abs(s["z"]))[:50]
    return request.app.state.templates.render(request, "trends.html", {
        "param": param, "params": PARAM_NAMES, "group": g, "unit": unit, "series": series,
        "unit_chart": unit_chart, "hist_chart": hist_chart, "outliers": outliers,
        "stats": stats, "scale": scale, "serial": serial,
    })
