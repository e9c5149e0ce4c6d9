"""Engineer pages: unit search (/units) and a unit's history of runs (/units/{serial}).

A unit is addressed by its serial number, as people type, scan and paste it; the numeric
form of older links (/units/{id}) redirects to the serial when no unit has that number
as its serial. Any stored serial has its page, one written before the serial rule
(station/serials.py) too: `{serial:anytext}` takes every character, a line break included,
where Starlette's `path` (`.*`) stops at one and the page was unreachable.
"""

from __future__ import annotations

import re

from fastapi import APIRouter, Request
from fastapi.responses import RedirectResponse, Response
from starlette.convertors import Convertor, register_url_convertor

from app.middleware.auth import Engineer, database
from app.middleware.errors import BadRequest, NotFound
from app.middleware.ids import INT64_MAX, QueryIds
from app.presenters.templating import path_segment
from station.history import RunHistory
from station.repeatability import repeatability
from station.store import queries
from station.store import runs as store_runs

router = APIRouter(include_in_schema=False)
#: The pages over the storage interface (station.history), which the fleet mounts too.
history_router = APIRouter(include_in_schema=False)

_DATE = re.compile(r"\d{4}-\d{2}-\d{2}")


class _AnyText(Convertor[str]):
    """The rest of a path, whatever characters it holds (slashes, CR, LF)."""

    regex = r"[\s\S]*"

    def convert(self, value: str) -> str:
        return value

    def to_string(self, value: str) -> str:
        return value


register_url_convertor("anytext", _AnyText())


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
            return RedirectResponse(unit_path(rows[0]["serial"]), 303)
        model_list = queries.models(conn)
    return request.app.state.templates.page(request, "units.html", "_units_table.html", {
        "rows": rows, "q": q, "models": model_list, "outcomes": queries.OUTCOMES,
        "limit": queries.PAGE_SIZE,
    })


@router.get("/units/{serial:anytext}/repeatability")
def repeatability_page(request: Request, user: Engineer, serial: str,
                       run: QueryIds = []) -> Response:  # noqa: B006
    """Each parameter's spread across the ticked runs against their mean reported sigma
    (station/repeatability.py; the same as GET /api/v1/units/{serial}/repeatability)."""
    with database(request).read() as conn:
        try:
            tables = store_runs.unit_solved_tables(conn, serial, run)
        except store_runs.RunSelectionError as e:
            raise BadRequest(f"{e}.") from e
    if tables is None:
        raise NotFound(f"There is no unit with the serial number “{serial}”.")
    try:
        rep = repeatability(tables)
    except ValueError as e:
        raise BadRequest(f"Tick at least two runs in the unit's history ({e}).") from e
    return request.app.state.templates.render(request, "repeatability.html", {
        "serial": serial, "rep": rep})


@history_router.get("/units/{serial:anytext}")
def unit(request: Request, user: Engineer, serial: str) -> Response:
    history: RunHistory = request.app.state.history
    found = history.unit_runs(serial)
    if found is None:
        by_id = _unit_id(serial)
        old = history.unit_serial(by_id) if by_id is not None else None
        if old is not None:
            return RedirectResponse(unit_path(old), 308)
        raise NotFound(f"There is no page at /units/{serial}: no unit has the serial "
                       f"number “{serial}”. Search for it under Units.")
    return request.app.state.templates.render(request, "unit.html", {
        "unit": found.unit, "runs": found.runs, "stations": found.stations})


# The station has both pages; the fleet server mounts the unit page only.
router.include_router(history_router)


def unit_path(serial: str) -> str:
    return "/units/" + path_segment(serial)


def _unit_id(text: str) -> int | None:
    """The row id of an old numeric link, when `text` is one in range (app/middleware/ids.py)."""
    if not text.isascii() or not text.isdigit():
        return None
    value = int(text)
    return value if 1 <= value <= INT64_MAX else None
