"""Engineer pages: unit search (/units) and a unit's history of runs (/units/{id})."""

from __future__ import annotations

import re

from fastapi import APIRouter, Request
from fastapi.responses import RedirectResponse, Response

from app.auth import Engineer, database
from app.errors import BadRequest, NotFound
from app.ids import PathId
from station.store import queries

router = APIRouter(include_in_schema=False)

_DATE = re.compile(r"\d{4}-\d{2}-\d{2}")


def _date(value: str, name: str) -> str:
    value = value.strip()
    if value and not _DATE.fullmatch(value):
        raise BadRequest(f"{name} must be a date like 2026-12-13, got {value!r}")
    return value


@router.get("/units")
def units(
    request: Request,
    user: Engineer,
    serial: str = "",
    model: str = "",
    date_from: str = "",
    date_to: str = "",
    outcome: str = "",
) -> Response:
    if outcome and outcome not in queries.OUTCOMES:
        raise BadRequest(f"outcome must be one of {', '.join(queries.OUTCOMES)}, got {outcome!r}")
    q = queries.UnitSearch(
        serial_prefix=serial.strip(), model=model.strip(),
        date_from=_date(date_from, "date_from"), date_to=_date(date_to, "date_to"),
        outcome=outcome,
    )
    with database(request).read() as conn:
        rows = queries.search_units(conn, q)
        if len(rows) == 1 and q.serial_prefix and rows[0]["serial"] == q.serial_prefix \
                and request.headers.get("HX-Request") != "true":
            # A scanned serial goes straight to the unit.
            return RedirectResponse(f"/units/{rows[0]['id']}", 303)
        model_list = queries.models(conn)
    return request.app.state.templates.page(request, "units.html", "_units_table.html", {
        "rows": rows, "q": q, "models": model_list, "outcomes": queries.OUTCOMES,
        "limit": queries.PAGE_SIZE,
    })


@router.get("/units/{unit_id}")
def unit(request: Request, user: Engineer, unit_id: PathId) -> Response:
    with database(request).read() as conn:
        u = queries.unit(conn, unit_id)
        if u is None:
            raise NotFound(f"There is no unit {unit_id}.")
        runs = queries.unit_runs(conn, unit_id)
    return request.app.state.templates.render(request, "unit.html", {"unit": u, "runs": runs})
