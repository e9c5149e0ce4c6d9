"""/trends: one coefficient over the runs of a unit, and its spread across units.

The charts fit the data (app/presenters/trend_charts.py): a unit's runs are a time series with
±1 sigma bars; across units, the latest value of each is a point with its bar while
there are few units, a histogram when there are many; the limits each run was judged
against are drawn in both. The unit's noise figures (station.store.trends.NOISE_TRENDS)
are trended the same way, without sigma bars, under their one-sided limits.
"""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import Response

from app.middleware.auth import Engineer, database
from app.middleware.errors import BadRequest, NotFound
from app.middleware.ids import QueryId
from app.presenters.trend_charts import (
    MAX_POINTS,
    histogram_chart,
    outliers,
    points_chart,
    spread,
)
from station.srt.params import GROUP_OF, PARAM_NAMES
from station.store import queries
from station.store.trends import NOISE_TRENDS, latest_per_unit, unit_series

router = APIRouter(include_in_schema=False)

TREND_NOISE = tuple(NOISE_TRENDS)


@router.get("/trends")
def trends(
    request: Request, user: Engineer, param: str = "kxx", unit_id: QueryId = None,
    serial: str = "",
) -> Response:
    if param in NOISE_TRENDS:  # a noise figure: in its own unit, a one-sided limit
        _, _, title, shown_unit = NOISE_TRENDS[param]
        scale, one_sided = 1.0, True
    elif param in GROUP_OF:
        g = GROUP_OF[param]
        title, scale, shown_unit, one_sided = g.title, g.display_scale, g.display_unit, False
    else:
        raise BadRequest(f"param must be one of {' '.join(PARAM_NAMES + TREND_NOISE)}, "
                         f"got {param!r}")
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
        across = latest_per_unit(conn, param, verdicts=False)
        if len(across) <= MAX_POINTS:  # few: each with its stored verdict, for the table
            across = latest_per_unit(conn, param)

    unit_chart = points_chart(
        series, title=f"{param} of {unit['serial']} by run ({shown_unit})"
        + ("" if one_sided else ", ±1 sigma"),
        unit=shown_unit, scale=scale, one_sided=one_sided) if unit and series else None
    stats = spread(across, scale)
    across_chart, outlier_rows = None, []
    if stats is not None:
        units = "1 unit" if stats.n == 1 else f"{stats.n} units"
        what = f"{param} across {units} (latest solved set, {shown_unit})"
        if stats.n <= MAX_POINTS:
            across_chart = points_chart(across, title=what + ("" if one_sided else ", ±1 sigma"),
                                        unit=shown_unit, scale=scale, one_sided=one_sided,
                                        x_label="latest run start (UTC)")
        else:
            across_chart = histogram_chart(across, title=what, unit=shown_unit, scale=scale,
                                           one_sided=one_sided)
            outlier_rows = outliers(across, scale, stats)
    return request.app.state.templates.render(request, "trends.html", {
        "param": param, "params": PARAM_NAMES + TREND_NOISE, "title": title,
        "shown_unit": shown_unit, "unit": unit, "series": series,
        "unit_chart": unit_chart, "across": across, "across_chart": across_chart,
        "outliers": outlier_rows, "stats": stats, "scale": scale, "serial": serial,
        "max_points": MAX_POINTS,
    })
