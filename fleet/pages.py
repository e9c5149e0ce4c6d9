"""The fleet's own pages: its home (the stations, a serial to look up). The engineer's
unit page is the station's (app/pages/units.py over fleet.history)."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import RedirectResponse, Response

from app.auth import Engineer
from app.errors import BadRequest
from app.pages.units import unit_path
from fleet import storage

router = APIRouter(include_in_schema=False)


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
