"""The fleet's own pages: its home (the stations, a serial to look up) and the trend of a
parameter across the fleet by station, model or the whole fleet over time. The engineer's
unit page is the station's (app/pages/units.py over fleet.history)."""

from __future__ import annotations

import math
import re
from datetime import UTC, datetime, timedelta

from fastapi import APIRouter, Request
from fastapi.responses import RedirectResponse, Response

from app.middleware.auth import Engineer
from app.middleware.errors import BadRequest
from app.pages.units import unit_path
from app.presenters.trend_charts import MAX_GROUPS, groups_chart
from fleet import storage
from station.srt.params import GROUP_OF, PARAM_NAMES

router = APIRouter(include_in_schema=False)

_DATE = re.compile(r"\d{4}-\d{2}-\d{2}")


@router.get("/")
def home(request: Request, user: Engineer) -> Response:
    with request.app.state.history.connection() as conn:
        stations = storage.stations(conn)
    return request.app.state.templates.render(request, "fleet.html", {"stations": stations})


@router.get("/find")
def find(request: Request, user: Engineer, serial: str = "") -> Response:
    if not serial.strip():
        raise BadRequest("Type or scan a serial number to look up.")
    return RedirectResponse(unit_path(serial.strip()), 303)


def _day(value: str, name: str) -> datetime | None:
    value = value.strip()
    if not value:
        return None
    if not _DATE.fullmatch(value):
        raise BadRequest(f"{name} must be a date like 2026-12-13, got {value!r}")
    try:
        return datetime.fromisoformat(value).replace(tzinfo=UTC)
    except ValueError as e:
        raise BadRequest(f"{name} {value!r} is not a date: {e}") from None


def combined(group: str, points: list[storage.TrendPoint]) -> dict:
    """A group's statistics over all its periods, pooled from the periods' own."""
    n = sum(p.n for p in points)
    mean = sum(p.n * (p.mean or 0.0) for p in points) / n
    ss = sum((p.n - 1) * (p.std or 0.0) ** 2 + p.n * ((p.mean or 0.0) - mean) ** 2
             for p in points)
    sig = [(p.n, p.mean_sigma) for p in points if p.mean_sigma is not None]
    return {"group": group, "n": n, "mean": mean,
            "std": math.sqrt(ss / (n - 1)) if n > 1 else None,
            "min": min(p.min for p in points if p.min is not None),
            "max": max(p.max for p in points if p.max is not None),
            "mean_sigma": (sum(k * s for k, s in sig) / sum(k for k, _ in sig)) if sig else None}


@router.get("/trends")
def trends(request: Request, user: Engineer, param: str = "kxx", by: str = "model",
           bucket: str = "week", model: str = "", station: str = "", date_from: str = "",
           date_to: str = "") -> Response:
    if param not in GROUP_OF:
        raise BadRequest(f"param must be one of {' '.join(PARAM_NAMES)}, got {param!r}")
    if by not in storage.GROUPS:
        raise BadRequest(f"by must be one of {', '.join(storage.GROUPS)}, got {by!r}")
    if bucket not in storage.BUCKETS:
        raise BadRequest(f"bucket must be one of {', '.join(storage.BUCKETS)}, got {bucket!r}")
    since = _day(date_from, "date_from")
    to = _day(date_to, "date_to")
    g = GROUP_OF[param]
    with request.app.state.history.connection() as conn:
        tr = storage.trend(conn, param, by=by, bucket=bucket,  # type: ignore[arg-type]
                           since=since, until=None if to is None else to + timedelta(days=1),
                           model=model.strip() or None, station=station.strip() or None)
    series = [s for s in tr.series if s.points]
    rows = sorted((combined(s.group, s.points) for s in series), key=lambda r: -r["n"])
    chart = None
    if series and len(series) <= MAX_GROUPS:
        chart = groups_chart(
            [(s.group, [(p.start.timestamp(), p.mean, p.std) for p in s.points])
             for s in series],
            title=f"{param} by {by}, mean per {bucket} ±1 std ({g.display_unit})",
            unit=g.display_unit, scale=g.display_scale)
    return request.app.state.templates.render(request, "fleet_trends.html", {
        "param": param, "params": PARAM_NAMES, "group": g, "by": by, "groups_by": storage.GROUPS,
        "bucket": bucket, "buckets": storage.BUCKETS, "model": model, "station": station,
        "date_from": date_from, "date_to": date_to, "rows": rows, "chart": chart,
        "n_runs": tr.n_runs, "scale": g.display_scale, "max_groups": MAX_GROUPS,
    })
